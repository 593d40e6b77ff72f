# The TLS variant of compose.yaml: the router accepts only mutual TLS and applies access control by
# certificate name (docker/zenoh/router-tls.json5); the estimator connects as hil-serve, its health
# check watches as hil-watch. Nothing speaks plain TCP.
#
#   docker/zenoh/make-certs.sh                  # once: a private CA and the certificates in docker/zenoh/certs/
#   docker compose -p magnav-hil -f docker/compose.yaml -f docker/compose.tls.yaml up --build
#
# On the host, `hil watch` needs a watcher certificate and the CA (docs/zenoh-security.md):
#   hil watch --zenoh-config my-watch-tls.json5   # connect tls/localhost:7447, hil-watch.pem/.key, ca.pem
version: "3.8"

services:
  zenoh-router:
    command: ["--config", "/etc/zenoh/router-tls.json5"]
    volumes:
      - ./zenoh/router-tls.json5:/etc/zenoh/router-tls.json5:ro
      - ./zenoh/certs:/etc/zenoh/certs:ro

  estimator:
    command:
      - hil
      - serve
      - --interface
      - socketcan
      - --channel
      - vcan0
      - --scenario
      - /recordings/${HIL_RECORDING:-magsat-1980-02-02}/scenario.toml
      - --truth
      - /recordings/${HIL_RECORDING:-magsat-1980-02-02}/truth.csv
      - --mcap
      - /out/run.mcap
      - --rrd
      - /out/run.rrd
      - --zenoh-config
      - /etc/hil/zenoh-tls.json5
    volumes:
      - ./zenoh/hil-client-tls.json5:/etc/hil/zenoh-tls.json5:ro
      - ./zenoh/hil-watch-tls.json5:/etc/hil/watch-tls.json5:ro
      - ./zenoh/certs:/etc/hil/certs:ro
    healthcheck:
      test: ["CMD", "hil", "watch", "--once", "--timeout", "10", "--zenoh-config", "/etc/hil/watch-tls.json5"]
