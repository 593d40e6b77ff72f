#!/usr/bin/env bash
# Write a private CA and the certificates of the zenoh TLS set-up to docker/zenoh/certs/ (or $1):
#   ca.pem / ca.key          the CA every side trusts (keep ca.key off the machines)
#   server.pem / server.key  the listening side: CN zenoh-router, SAN zenoh-router, localhost, 127.0.0.1
#   hil-serve.pem / .key     client certificate of the estimator (the router's ACL subject "estimator")
#   hil-watch.pem / .key     client certificate of watchers (the ACL subject "watcher")
# EC P-256 keys, valid for DAYS days (default 365). Needs openssl.
set -euo pipefail
out=${1:-"$(dirname "$0")/certs"}
days=${DAYS:-365}
mkdir -p "$out"
cd "$out"
umask 077

openssl ecparam -name prime256v1 -genkey -noout | openssl pkcs8 -topk8 -nocrypt -out ca.key
openssl req -x509 -new -key ca.key -sha256 -days "$days" -subj "/CN=magnav-hil zenoh CA" \
  -addext "basicConstraints=critical,CA:TRUE" -addext "keyUsage=critical,keyCertSign,cRLSign" -out ca.pem

leaf() {  # name common-name extensions
  openssl ecparam -name prime256v1 -genkey -noout | openssl pkcs8 -topk8 -nocrypt -out "$1.key"
  openssl req -new -key "$1.key" -subj "/CN=$2" -out "$1.csr"
  printf '%s\n' "basicConstraints=critical,CA:FALSE" "keyUsage=critical,digitalSignature" "$3" > "$1.ext"
  openssl x509 -req -in "$1.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -sha256 -days "$days" \
    -extfile "$1.ext" -out "$1.pem" 2>/dev/null
  rm -f "$1.csr" "$1.ext"
}
leaf server zenoh-router "extendedKeyUsage=serverAuth
subjectAltName=DNS:zenoh-router,DNS:localhost,IP:127.0.0.1"
leaf hil-serve hil-serve "extendedKeyUsage=clientAuth"
leaf hil-watch hil-watch "extendedKeyUsage=clientAuth"
rm -f ca.srl
chmod 644 ./*.pem
chmod 600 ./*.key
echo "certificates in $(pwd): $(ls | tr "\n" " ")"
