"""docker/compose.yaml, docker/Dockerfile and the zenoh configs: valid, consistent, and runnable by the CLI.

* ``docker compose config`` must accept the file (where the docker client has the compose plugin;
  skipped with the reason elsewhere, never faked).
* Every ``hil`` / ``firmware-sim`` command the compose file runs (service commands and health
  checks, ``sh -c`` scripts included) must parse with the real CLI parsers
  (``hil.cli.build_parser()``, ``firmware_sim.cli.build_parser()``): the subcommand must exist and
  every flag must be accepted.  A failure names the service, the command and argparse's complaint.
* The structure docs/guide/socketcan.md describes: a NET_ADMIN vcan sidecar whose network
  namespace the estimator and the front end share, a zenoh router on a pinned version matching the
  Python client, explicit endpoints that agree between router and client, an output volume holding
  the MCAP and RRD paths.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCKER = REPO / "docker"
COMPOSE = DOCKER / "compose.yaml"
CLI_PROGRAMS = ("hil", "firmware-sim")


def _compose_plugin() -> tuple[bool, str]:
    docker = shutil.which("docker")
    if docker is None:
        return False, "no docker client on PATH"
    try:
        cp = subprocess.run([docker, "compose", "version"], capture_output=True, text=True, timeout=30,
                            check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"`docker compose version` could not run: {exc}"
    if cp.returncode != 0:
        why = (cp.stderr or cp.stdout).strip().splitlines()
        first = why[0] if why else ""
        return False, f"the docker client has no compose plugin (`docker compose version`: {first})"
    return True, cp.stdout.strip()


HAS_COMPOSE, COMPOSE_WHY = _compose_plugin()

_VAR = re.compile(r"\$\{(\w+)(?::?-([^}]*))?\}")


def _interpolate(value: Any) -> Any:
    """Compose's ``${NAME}`` / ``${NAME:-default}`` interpolation (environment, else the default)."""
    if isinstance(value, str):
        return _VAR.sub(lambda m: os.environ.get(m.group(1)) or (m.group(2) or ""), value)
    if isinstance(value, list):
        return [_interpolate(v) for v in value]
    if isinstance(value, dict):
        return {k: _interpolate(v) for k, v in value.items()}
    return value


def _load_compose() -> dict[str, Any]:
    """The resolved model: ``docker compose config --format json`` when available, else PyYAML."""
    if HAS_COMPOSE:
        cp = subprocess.run(["docker", "compose", "-f", str(COMPOSE), "config", "--format", "json"],
                            capture_output=True, text=True, timeout=60, check=True)
        doc: dict[str, Any] = json.loads(cp.stdout)
        return doc
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read compose.yaml without docker compose")
    with open(COMPOSE, encoding="utf-8") as fh:
        raw = yaml.safe_load(fh)  # resolves the YAML anchors and merge keys (<<: *hil-image)
    return dict(_interpolate(raw))


MODEL = _load_compose()
SERVICES: dict[str, dict[str, Any]] = MODEL["services"]


def _argvs(spec: Any) -> list[list[str]]:
    """Command lines in a compose ``command`` or healthcheck ``test`` (exec form, string or sh -c)."""
    if spec is None:
        return []
    if isinstance(spec, str):
        return _script_argvs(spec)
    argv = [str(a) for a in spec]
    if argv and argv[0] in ("CMD", "CMD-SHELL", "NONE"):
        kind, argv = argv[0], argv[1:]
        if kind == "CMD-SHELL":
            return _script_argvs(" ".join(argv))
        if kind == "NONE":
            return []
    if len(argv) >= 3 and Path(argv[0]).name in ("sh", "bash", "ash") and argv[1] == "-c":
        return _script_argvs(argv[2])
    return [argv]


def _script_argvs(script: str) -> list[list[str]]:
    """Simple commands of a shell script (split at ``&&``, ``||``, ``;``, ``|``; ``exec`` dropped)."""
    lexer = shlex.shlex(script, posix=True, punctuation_chars=True)
    lexer.whitespace_split = True
    out: list[list[str]] = [[]]
    for tok in lexer:
        if tok in ("&&", "||", ";", "|", "&"):
            out.append([])
        elif tok == "exec" and not out[-1]:
            continue
        else:
            out[-1].append(tok)
    return [a for a in out if a]


def _cli_commands() -> list[tuple[str, list[str]]]:
    found: list[tuple[str, list[str]]] = []
    for name, svc in SERVICES.items():
        for where, spec in (("command", svc.get("command")),
                            ("healthcheck", (svc.get("healthcheck") or {}).get("test"))):
            for argv in _argvs(spec):
                if Path(argv[0]).name in CLI_PROGRAMS:
                    found.append((f"{name}.{where}", argv))
    return found


CLI_COMMANDS = _cli_commands()


def _parser_for(program: str) -> Callable[[], Any]:
    if program == "hil":
        from hil.cli import build_parser
    else:
        from firmware_sim.cli import build_parser
    return build_parser


def _subparsers(parser: Any) -> dict[str, Any]:
    """Subcommand name -> its parser (argparse keeps them in the _SubParsersAction's choices)."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


# ---------------------------------------------------------------- docker compose itself


def _compose_validators() -> list[list[str]]:
    """Every compose implementation present: the docker CLI plugin (v2) and/or Debian's
    ``docker-compose`` (v1, installed by .ci/run; it validates the same file schema)."""
    found = [["docker", "compose"]] if HAS_COMPOSE else []
    if shutil.which("docker-compose"):
        found.append(["docker-compose"])
    return found


@pytest.mark.skipif(not (HAS_COMPOSE or shutil.which("docker-compose")),
                    reason=COMPOSE_WHY + "; and no docker-compose (v1) either")
@pytest.mark.parametrize("tool", _compose_validators(), ids=lambda t: " ".join(t))
def test_docker_compose_config_accepts_the_file(tool: list[str]) -> None:
    cp = subprocess.run([*tool, "-f", str(COMPOSE), "config", "--quiet"],
                        capture_output=True, text=True, timeout=60, check=False)
    assert cp.returncode == 0, cp.stderr


@pytest.mark.skipif(not (HAS_COMPOSE or shutil.which("docker-compose")), reason=COMPOSE_WHY)
def test_docker_compose_config_rejects_a_broken_file(tmp_path: Path) -> None:
    """Guard the guard: the same validator fails on a file with a wrong type."""
    tool = _compose_validators()[0]
    bad = tmp_path / "compose.yaml"
    bad.write_text(COMPOSE.read_text().replace('network_mode: "service:vcan"', "network_mode: 42"))
    cp = subprocess.run([*tool, "-f", str(bad), "config", "--quiet"],
                        capture_output=True, text=True, timeout=60, check=False)
    assert cp.returncode != 0


# ---------------------------------------------------------------- the CLI commands it runs


def test_compose_runs_the_expected_commands() -> None:
    """The extraction itself: these are the commands the integrator must provide."""
    heads = {(where, tuple(argv[:2])) for where, argv in CLI_COMMANDS}
    assert heads == {
        ("vcan.command", ("hil", "vcan")),
        ("vcan.healthcheck", ("hil", "vcan")),
        ("estimator.command", ("hil", "serve")),
        ("estimator.healthcheck", ("hil", "watch")),
        ("frontend.command", ("firmware-sim", "play")),
    }


@pytest.mark.parametrize(("where", "argv"), CLI_COMMANDS, ids=[w for w, _ in CLI_COMMANDS])
def test_compose_command_parses_with_the_cli(where: str, argv: list[str]) -> None:
    parser = _parser_for(Path(argv[0]).name)()
    sub = argv[1]
    available = _subparsers(parser)
    assert sub in available, (f"{where}: `{argv[0]} {sub}` does not exist; "
                              f"{argv[0]} has: {', '.join(sorted(available)) or 'no subcommands yet'}")
    # Exact flag names: argparse would also accept a prefix (--zenoh-config for --zenoh-config-file).
    known = {opt for action in available[sub]._actions for opt in action.option_strings}
    unknown = [tok.split("=", 1)[0] for tok in argv[2:]
               if tok.startswith("--") and tok.split("=", 1)[0] not in known]
    assert not unknown, f"{where}: `{argv[0]} {sub}` has no flag(s) {', '.join(unknown)}"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            args = parser.parse_args(argv[1:])
        except SystemExit as exc:
            pytest.fail(f"{where}: `{shlex.join(argv)}` is rejected (exit {exc.code}): "
                        f"{err.getvalue().strip()}")
    if argv[0] == "hil":  # hil.cli.main dispatches on args.func; firmware-sim on args.command
        assert callable(getattr(args, "func", None)), f"{where}: `hil {sub}` sets no func"


# ---------------------------------------------------------------- structure


def test_vcan_sidecar_owns_the_network_namespace() -> None:
    vcan = SERVICES["vcan"]
    assert "NET_ADMIN" in vcan["cap_add"]
    assert vcan.get("user") == "root"
    for name in ("estimator", "frontend"):
        svc = SERVICES[name]
        assert svc["network_mode"] == "service:vcan", name
        assert "vcan" in svc["depends_on"], name
        assert "cap_add" not in svc, f"{name} must not need privileges"
    assert SERVICES["estimator"]["depends_on"]["vcan"]["condition"] == "service_healthy"
    assert SERVICES["frontend"]["depends_on"]["estimator"]["condition"] == "service_healthy"
    assert all("healthcheck" in SERVICES[n] for n in ("vcan", "zenoh-router", "estimator"))


def _flag(argv: list[str], flag: str) -> str:
    assert flag in argv, f"{flag} missing from {shlex.join(argv)}"
    return argv[argv.index(flag) + 1]


def test_both_ends_use_socketcan_on_vcan0() -> None:
    for where, argv in CLI_COMMANDS:
        if where in ("estimator.command", "frontend.command"):
            assert _flag(argv, "--interface") == "socketcan", where
            assert _flag(argv, "--channel") == "vcan0", where
    vcan_cmds = [argv for where, argv in CLI_COMMANDS if where.startswith("vcan.")]
    assert all(_flag(argv, "--name") == "vcan0" for argv in vcan_cmds)


def _mount_targets(svc: dict[str, Any]) -> dict[str, str]:
    """target -> source of a service's volumes (short ``src:dst[:ro]`` or long form)."""
    out: dict[str, str] = {}
    for v in svc.get("volumes", []):
        if isinstance(v, str):
            src, dst = v.split(":")[:2]
        else:
            src, dst = v.get("source", ""), v["target"]
        out[dst] = src
    return out


def _under(path: str, mounts: dict[str, str]) -> str | None:
    return next((t for t in mounts if path == t or path.startswith(t.rstrip("/") + "/")), None)


def test_outputs_go_to_a_volume_and_inputs_are_mounted() -> None:
    est = SERVICES["estimator"]
    serve = next(argv for where, argv in CLI_COMMANDS if where == "estimator.command")
    mounts = _mount_targets(est)
    for flag, suffix in (("--mcap", ".mcap"), ("--rrd", ".rrd")):
        path = _flag(serve, flag)
        assert path.endswith(suffix)
        target = _under(path, mounts)
        assert target is not None, f"{flag} {path} is not on a volume"
        assert mounts[target] in MODEL.get("volumes", {}), f"{target} should be a named volume"
    for where, argv in CLI_COMMANDS:
        svc_mounts = _mount_targets(SERVICES[where.split(".")[0]])
        for tok in argv:
            if tok.startswith(("/recordings/", "/etc/hil/")):
                assert _under(tok, svc_mounts) is not None, f"{where}: {tok} is not mounted"


def _host_path(src: str) -> Path:
    """A bind-mount source on the host: compose resolves relative paths against docker/."""
    return Path(src) if Path(src).is_absolute() else (DOCKER / src).resolve()


def test_mounted_host_files_exist() -> None:
    for name, svc in SERVICES.items():
        for _target, src in _mount_targets(svc).items():
            if src.startswith((".", "/")):  # a bind mount, not a named volume
                assert _host_path(src).exists(), f"{name}: {src} (relative to docker/) is missing"


def test_zenoh_router_image_is_pinned_to_the_python_client_version() -> None:
    image = SERVICES["zenoh-router"]["image"]
    repo, _, tag = image.partition(":")
    assert repo == "eclipse/zenoh"
    assert re.fullmatch(r"\d+\.\d+\.\d+", tag), f"pin an exact version, not {tag!r}"
    client = metadata.version("eclipse-zenoh")
    assert tag.split(".")[:2] == client.split(".")[:2], f"router {tag} vs eclipse-zenoh {client}"


def _router_config() -> str:
    argv = [str(a) for a in SERVICES["zenoh-router"]["command"]]
    target = _flag(argv, "--config")
    src = _mount_targets(SERVICES["zenoh-router"])[target]
    return src


def test_zenoh_configs_load_and_agree() -> None:
    zenoh = pytest.importorskip("zenoh")
    router_src = _router_config()
    client_src = _mount_targets(SERVICES["estimator"])["/etc/hil/zenoh.json5"]
    router = zenoh.Config.from_file(str(_host_path(router_src)))
    client = zenoh.Config.from_file(str(_host_path(client_src)))
    assert json.loads(router.get_json("mode")) == "router"
    assert json.loads(client.get_json("mode")) == "client"
    for cfg in (router, client):
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False  # does not cross bridges
    listen = json.loads(router.get_json("listen/endpoints"))
    connect = json.loads(client.get_json("connect/endpoints"))
    assert listen == ["tcp/0.0.0.0:7447"]
    assert connect == ["tcp/zenoh-router:7447"]  # the router's service name and listen port
    published = [str(p) for p in SERVICES["zenoh-router"].get("ports", [])]
    assert published, "the router port should be published for host-side `hil watch`"
    for p in published:
        # short "127.0.0.1:7447:7447" or the resolved long form {"host_ip": ..., "target": 7447}
        assert "127.0.0.1" in p and "7447" in p, f"publish on loopback only: {p}"


def test_dockerfile_base_and_contents() -> None:
    text = (DOCKER / "Dockerfile").read_text(encoding="utf-8")
    code = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    assert code[0] == "FROM python:3.11-slim"
    assert not any(ln.startswith("ENTRYPOINT") for ln in code), "no entrypoint: commands are the CLI's"
    assert "can-utils" in text and "iproute2" in text
    assert re.search(r"pip install [^\n]*\.", text)
    for path in ("pyproject.toml", "README.md", "hil", "firmware_sim"):
        assert re.search(rf"^COPY .*\b{re.escape(path)}\b", text, re.M), path
        assert (REPO / path).exists(), path


# ---------------------------------------------------------------- the TLS variant (compose.tls.yaml)

COMPOSE_TLS = DOCKER / "compose.tls.yaml"


def _load_tls_override() -> dict[str, Any]:
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to read compose.tls.yaml")
    with open(COMPOSE_TLS, encoding="utf-8") as fh:
        return dict(_interpolate(yaml.safe_load(fh)))


@pytest.mark.skipif(not (HAS_COMPOSE or shutil.which("docker-compose")),
                    reason=COMPOSE_WHY + "; and no docker-compose (v1) either")
@pytest.mark.parametrize("tool", _compose_validators(), ids=lambda t: " ".join(t))
def test_docker_compose_config_accepts_the_tls_variant(tool: list[str]) -> None:
    cp = subprocess.run([*tool, "-f", str(COMPOSE), "-f", str(COMPOSE_TLS), "config"],
                        capture_output=True, text=True, timeout=60, check=False)
    assert cp.returncode == 0, cp.stderr
    merged = cp.stdout
    assert "router-tls.json5" in merged and "hil-client-tls.json5" in merged
    assert "/etc/hil/zenoh-tls.json5" in merged and "/etc/hil/watch-tls.json5" in merged


def test_tls_variant_commands_parse_and_mounts_exist() -> None:
    tls = _load_tls_override()["services"]
    assert set(tls) == {"zenoh-router", "estimator"}
    est = tls["estimator"]
    serve_argv = [str(a) for a in est["command"]]
    assert serve_argv[:2] == ["hil", "serve"]
    plain = [str(a) for a in SERVICES["estimator"]["command"]]
    assert serve_argv[:-1] == plain[:-1] and serve_argv[-1] == "/etc/hil/zenoh-tls.json5"  # only the config
    health = _argvs(est["healthcheck"]["test"])
    for argv in [serve_argv, *health]:
        test_compose_command_parses_with_the_cli("estimator (tls)", argv)
    mounts = _mount_targets(est)
    assert mounts[_flag(serve_argv, "--zenoh-config")] == "./zenoh/hil-client-tls.json5"
    assert mounts[_flag(health[0], "--zenoh-config")] == "./zenoh/hil-watch-tls.json5"
    router = tls["zenoh-router"]
    assert _mount_targets(router)[_flag([str(a) for a in router["command"]], "--config")] == \
        "./zenoh/router-tls.json5"
    for svc in tls.values():
        for src in _mount_targets(svc).values():
            assert _host_path(src).exists(), f"{src} (relative to docker/) is missing"


def _json5_tls_paths(cfg: Any) -> list[str]:
    tls = json.loads(cfg.get_json("transport/link/tls"))
    return [v for k, v in tls.items() if isinstance(v, str) and k.endswith(("certificate", "private_key"))]


def test_tls_configs_use_tls_only_and_the_mounted_certificates() -> None:
    zenoh = pytest.importorskip("zenoh")
    tls = _load_tls_override()["services"]
    router = zenoh.Config.from_file(str(DOCKER / "zenoh" / "router-tls.json5"))
    assert json.loads(router.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    assert json.loads(router.get_json("transport/link/tls/enable_mtls")) is True
    acl = json.loads(router.get_json("access_control"))
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    names = {n for s in acl["subjects"] for n in s.get("cert_common_names", [])}
    assert names == {"hil-serve", "hil-watch"}
    router_certs = [t for t, _ in _mount_targets(tls["zenoh-router"]).items() if t.endswith("certs")]
    assert all(p.startswith(router_certs[0] + "/") for p in _json5_tls_paths(router))
    est_certs = next(t for t in _mount_targets(tls["estimator"]) if t.endswith("certs"))
    for name, cn in (("hil-client-tls.json5", "hil-serve"), ("hil-watch-tls.json5", "hil-watch")):
        cfg = zenoh.Config.from_file(str(DOCKER / "zenoh" / name))
        assert json.loads(cfg.get_json("connect/endpoints")) == ["tls/zenoh-router:7447"]
        assert json.loads(cfg.get_json("transport/link/tls/enable_mtls")) is True
        paths = _json5_tls_paths(cfg)
        assert all(p.startswith(est_certs + "/") for p in paths)
        assert f"{est_certs}/{cn}.pem" in paths  # the certificate whose name the router's ACL knows


@pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")
def test_make_certs_writes_what_the_tls_configs_use(tmp_path: Path) -> None:
    x509 = pytest.importorskip("cryptography.x509")
    from cryptography.x509.oid import NameOID

    cp = subprocess.run(["bash", str(DOCKER / "zenoh" / "make-certs.sh"), str(tmp_path)], capture_output=True,
                        text=True, timeout=120, check=False)
    assert cp.returncode == 0, cp.stderr
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    for stem, cn in (("server", "zenoh-router"), ("hil-serve", "hil-serve"), ("hil-watch", "hil-watch")):
        cert = x509.load_pem_x509_certificate((tmp_path / f"{stem}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == cn
        assert cert.issuer == ca.subject
        cert.verify_directly_issued_by(ca)
        assert (tmp_path / f"{stem}.key").stat().st_mode & 0o077 == 0  # private keys: owner only
    server = x509.load_pem_x509_certificate((tmp_path / "server.pem").read_bytes())
    san = server.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "zenoh-router" in san.get_values_for_type(x509.DNSName)  # the host the clients connect to
