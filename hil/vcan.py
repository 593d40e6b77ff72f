"""Linux virtual CAN (vcan) interfaces: create, remove, inspect, and pick the default CAN bus.

The service talks to the magnetometer front end over SocketCAN when the kernel has it
(docs/guide/socketcan.md: the
default picks socketcan when vcan0 is up) and over python-can's ``udp_multicast`` otherwise.  This
module is the small, dependency-free adapter between that choice and the operating system:

* :func:`vcan_status` / :func:`vcan_is_up` read ``/sys/class/net/<name>/{type,flags,operstate}``;
  they need no privileges and never raise for a missing interface.
* :func:`vcan_up` / :func:`vcan_down` run ``ip link add|set|delete`` (iproute2) through
  :mod:`subprocess`; they need root or ``CAP_NET_ADMIN`` and the ``vcan`` kernel module.  When
  something is missing they raise :class:`hil.errors.TransportError` with a message that says
  what to do (``modprobe vcan``, ``sudo``, install iproute2).
* :func:`default_can_interface` returns the python-can ``(interface, channel)`` pair to use.
* :func:`register` adds ``hil vcan up|down|status [--name NAME]`` to the command line.

Why ``/sys`` and not netlink: ``/sys/class/net`` is readable by anyone, also inside containers that
share a network namespace (``network_mode: "service:vcan"``), and tells all a health check needs.
``type`` is the ARP hardware type (``ARPHRD_CAN`` = 280 for vcan and real CAN controllers alike);
bit 0 of ``flags`` is ``IFF_UP``.  ``operstate`` of a vcan that is up reads ``unknown`` (vcan has no
carrier), so "up" is decided by ``IFF_UP``, not by ``operstate``.

Example (as root, on a kernel with vcan)::

    >>> from hil.vcan import vcan_up, vcan_is_up, vcan_down
    >>> vcan_up("vcan0"); vcan_is_up("vcan0")
    True
    >>> vcan_down("vcan0")
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import socket
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hil.errors import HilError, TransportError

__all__ = [
    "ARPHRD_CAN",
    "CAP_NET_ADMIN",
    "VcanStatus",
    "af_can_available",
    "default_can_interface",
    "register",
    "run",
    "vcan_down",
    "vcan_is_up",
    "vcan_status",
    "vcan_up",
]

#: ARP hardware type of CAN interfaces (``include/uapi/linux/if_arp.h``).
ARPHRD_CAN = 280
#: ``IFF_UP`` bit of ``/sys/class/net/<name>/flags`` (``include/uapi/linux/if.h``).
IFF_UP = 0x1
#: Capability number of ``CAP_NET_ADMIN`` (``include/uapi/linux/capability.h``).
CAP_NET_ADMIN = 12
#: Default interface name (docs/guide/socketcan.md).
DEFAULT_VCAN = "vcan0"

SYS_CLASS_NET = Path("/sys/class/net")
_IP_TIMEOUT_S = 10.0


@dataclass(frozen=True)
class VcanStatus:
    """What ``/sys/class/net/<name>`` says about one interface.

    ``exists``: the interface is present in this network namespace; ``is_can``: its ARP type is
    ``ARPHRD_CAN`` (vcan or a real controller); ``up``: ``IFF_UP`` is set; ``operstate``: the raw
    ``operstate`` text (``"unknown"`` for a vcan that is up, ``"down"`` otherwise), ``""`` if absent.
    """

    name: str
    exists: bool
    is_can: bool
    up: bool
    operstate: str

    def describe(self) -> str:
        """One line for people: ``vcan0: up (CAN, operstate unknown)``."""
        if not self.exists:
            return f"{self.name}: absent"
        kind = "CAN" if self.is_can else "not a CAN interface"
        return f"{self.name}: {'up' if self.up else 'down'} ({kind}, operstate {self.operstate or '?'})"


def _read_sys(name: str, attr: str) -> str | None:
    try:
        return (SYS_CLASS_NET / name / attr).read_text(encoding="ascii").strip()
    except OSError:
        return None


def _check_name(name: str) -> None:
    # Linux IFNAMSIZ is 16 including the NUL; '/' and whitespace are not allowed in names.
    if not name or len(name) > 15 or "/" in name or any(c.isspace() for c in name) or name in (".", ".."):
        raise TransportError(f"invalid network interface name {name!r} (1-15 characters, no '/' or spaces)")


def vcan_status(name: str = DEFAULT_VCAN) -> VcanStatus:
    """Read the state of interface ``name`` from ``/sys/class/net`` (no privileges needed)."""
    _check_name(name)
    if not (SYS_CLASS_NET / name).exists():
        return VcanStatus(name, exists=False, is_can=False, up=False, operstate="")
    type_text = _read_sys(name, "type")
    flags_text = _read_sys(name, "flags")
    is_can = type_text is not None and type_text.isdigit() and int(type_text) == ARPHRD_CAN
    try:
        up = flags_text is not None and bool(int(flags_text, 16) & IFF_UP)
    except ValueError:
        up = False
    return VcanStatus(name, exists=True, is_can=is_can, up=up, operstate=_read_sys(name, "operstate") or "")


def vcan_is_up(name: str = DEFAULT_VCAN) -> bool:
    """True when ``name`` exists, is a CAN interface (``ARPHRD_CAN``) and is administratively up."""
    st = vcan_status(name)
    return st.exists and st.is_can and st.up


def af_can_available() -> bool:
    """True when this kernel lets us open a raw CAN socket (``AF_CAN``/``CAN_RAW``).

    Fails here with ``EAFNOSUPPORT`` (errno 97) on kernels built without CAN.
    """
    af_can = getattr(socket, "AF_CAN", None)
    if af_can is None:
        return False
    try:
        with socket.socket(af_can, socket.SOCK_RAW, socket.CAN_RAW):
            return True
    except OSError:
        return False


def default_can_interface() -> tuple[str, str]:
    """The python-can ``(interface, channel)`` to use by default (docs/guide/socketcan.md).

    ``("socketcan", "vcan0")`` when vcan0 is up and ``AF_CAN`` sockets work; otherwise
    ``("udp_multicast", UdpMulticastBus.DEFAULT_GROUP_IPv6)``, python-can's default IPv6 group, which
    works across processes on any kernel.
    """
    if vcan_is_up(DEFAULT_VCAN) and af_can_available():
        return "socketcan", DEFAULT_VCAN
    from can.interfaces.udp_multicast import UdpMulticastBus

    return "udp_multicast", str(UdpMulticastBus.DEFAULT_GROUP_IPv6)


# ---------------------------------------------------------------- diagnosis


def _has_net_admin() -> bool:
    """``CAP_NET_ADMIN`` in the effective set (``CapEff`` of ``/proc/self/status``).

    Root normally has it; root in a container without ``cap_add: [NET_ADMIN]`` does not, and a
    non-root user granted the capability does.  Without a readable ``/proc``: ``euid == 0``.
    """
    try:
        for line in Path("/proc/self/status").read_text(encoding="ascii").splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> CAP_NET_ADMIN & 1)
    except (OSError, ValueError, IndexError):
        pass
    return os.geteuid() == 0


def _vcan_module_loaded() -> bool:
    """``/sys/module/vcan`` exists (loaded or built in) or ``/proc/modules`` lists ``vcan``."""
    if Path("/sys/module/vcan").exists():
        return True
    try:
        text = Path("/proc/modules").read_text(encoding="ascii")
    except OSError:
        return False
    return any(line.split(" ", 1)[0] == "vcan" for line in text.splitlines())


def _modinfo_vcan() -> tuple[bool, str]:
    """Ask ``modinfo vcan`` whether the running kernel ships the module: ``(found, detail)``."""
    exe = shutil.which("modinfo")
    if exe is None:
        return False, "modinfo not found (install kmod)"
    try:
        cp = subprocess.run([exe, "-n", "vcan"], capture_output=True, text=True, timeout=_IP_TIMEOUT_S,
                            check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"modinfo failed: {exc}"
    if cp.returncode == 0:
        return True, cp.stdout.strip()
    return False, (cp.stderr.strip() or cp.stdout.strip() or f"modinfo exited {cp.returncode}")


def _module_problem() -> str | None:
    """A message when vcan is neither loaded nor loadable, else ``None``."""
    if _vcan_module_loaded():
        return None
    found, detail = _modinfo_vcan()
    if found:
        return None
    can = "AF_CAN sockets work" if af_can_available() else "AF_CAN sockets are not supported either"
    return (f"the vcan kernel module is not loaded (no /sys/module/vcan, not in /proc/modules) and kernel "
            f"{platform.release()} does not ship it ({detail}); {can}. Load it on the host with "
            f"`sudo modprobe vcan` (containers cannot load modules: the host must do it), or use a kernel "
            f"with CAN (CONFIG_CAN_VCAN), e.g. the VM stage .ci/vm/run-stage.sh")


def _privilege_problem(action: str) -> str | None:
    if _has_net_admin():
        return None
    return (f"{action} needs root or CAP_NET_ADMIN (this process, uid {os.geteuid()}, lacks CAP_NET_ADMIN): "
            f"run it with sudo, or give the container cap_add: [NET_ADMIN]")


def _ip_exe() -> str:
    exe = shutil.which("ip")
    if exe is None:
        raise TransportError("the `ip` command (iproute2) was not found on PATH: install iproute2 "
                             "(apt-get install iproute2)")
    return exe


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    exe = _ip_exe()
    try:
        return subprocess.run([exe, *args], capture_output=True, text=True, timeout=_IP_TIMEOUT_S,
                              check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise TransportError(f"`ip {' '.join(args)}` could not run: {exc}") from None


def _fail(cmd: str, cp: subprocess.CompletedProcess[str], action: str) -> TransportError:
    """Turn a failed ``ip`` call into an error that names the likely cause first."""
    err = (cp.stderr or cp.stdout).strip() or f"exit code {cp.returncode}"
    causes = [p for p in (_privilege_problem(action), _module_problem()) if p]
    cause = "; ".join(causes) if causes else "see the message of ip above"
    return TransportError(f"`{cmd}` failed: {err}. Cause: {cause}")


def _link_kind(name: str) -> str | None:
    """``info_kind`` of ``ip -details -json link show`` (``"vcan"`` for a vcan), or ``None``."""
    cp = _ip("-details", "-json", "link", "show", "dev", name)
    if cp.returncode != 0:
        return None
    try:
        info: list[dict[str, Any]] = json.loads(cp.stdout)
        kind = info[0].get("linkinfo", {}).get("info_kind")
    except (ValueError, IndexError, AttributeError, TypeError):
        return None
    return str(kind) if kind is not None else None


# ---------------------------------------------------------------- actions


def vcan_up(name: str = DEFAULT_VCAN) -> VcanStatus:
    """Create vcan interface ``name`` if absent and set it up; idempotent. Returns the new status.

    Runs ``ip link add dev NAME type vcan`` and ``ip link set up NAME``.  Raises
    :class:`~hil.errors.TransportError` when ``ip`` is missing, privileges are lacking (hint: sudo),
    the vcan module is missing (hint: ``modprobe vcan``), or ``name`` exists and is not CAN.
    """
    st = vcan_status(name)
    if st.exists and not st.is_can:
        raise TransportError(f"{name} exists but is not a CAN interface (ARP type is not {ARPHRD_CAN}); "
                             f"choose another name")
    if st.exists and st.up:
        return st
    _ip_exe()
    if not st.exists:
        # Diagnose before calling ip: its own messages ("Unknown device type", "Operation not
        # permitted") do not say what to do.
        problems = [p for p in (_module_problem(), _privilege_problem(f"creating {name}")) if p]
        if problems:
            raise TransportError(f"cannot create {name}: " + "; ".join(problems))
        cp = _ip("link", "add", "dev", name, "type", "vcan")
        if cp.returncode != 0 and not vcan_status(name).exists:
            raise _fail(f"ip link add dev {name} type vcan", cp, f"creating {name}")
    cp = _ip("link", "set", "up", name)
    if cp.returncode != 0:
        raise _fail(f"ip link set up {name}", cp, f"setting {name} up")
    st = vcan_status(name)
    if not (st.exists and st.up):
        raise TransportError(f"{name} is still not up after `ip link set up {name}` ({st.describe()})")
    return st


def vcan_down(name: str = DEFAULT_VCAN) -> VcanStatus:
    """Remove vcan interface ``name`` (``ip link delete dev NAME``); nothing to do if absent.

    Refuses to delete an interface whose link kind is not ``vcan`` (a real CAN controller or
    anything else).  Raises :class:`~hil.errors.TransportError` as :func:`vcan_up` does.
    """
    st = vcan_status(name)
    if not st.exists:
        return st
    kind = _link_kind(name)
    if kind != "vcan":
        raise TransportError(f"{name} is not a vcan interface (link kind {kind!r}): refusing to delete it")
    problem = _privilege_problem(f"deleting {name}")
    if problem:
        raise TransportError(f"cannot delete {name}: {problem}")
    cp = _ip("link", "delete", "dev", name)
    if cp.returncode != 0 and vcan_status(name).exists:
        raise _fail(f"ip link delete dev {name}", cp, f"deleting {name}")
    return vcan_status(name)


# ---------------------------------------------------------------- command line


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add ``hil vcan up|down|status [--name NAME] [--json]``; sets ``func`` to :func:`run`."""
    p: argparse.ArgumentParser = subparsers.add_parser(
        "vcan",
        help="create, remove or inspect a virtual CAN interface (vcan0)",
        description="Create (up), remove (down) or inspect (status) a Linux virtual CAN interface. "
                    "up/down need root or CAP_NET_ADMIN and the vcan module (host: `sudo modprobe vcan`). "
                    "status exits 0 when the interface is up, 1 otherwise, so it serves as a health check.",
    )
    p.add_argument("action", choices=("up", "down", "status"), help="what to do")
    p.add_argument("--name", default=DEFAULT_VCAN, help=f"interface name (default {DEFAULT_VCAN})")
    p.add_argument("--json", action="store_true", help="status: print one JSON object")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Execute ``hil vcan``; returns the exit code (errors: message on stderr, 1)."""
    try:
        if args.action == "up":
            print(vcan_up(args.name).describe())
            return 0
        if args.action == "down":
            print(vcan_down(args.name).describe())
            return 0
        st = vcan_status(args.name)
        interface, channel = default_can_interface()
        if getattr(args, "json", False):
            print(json.dumps({**asdict(st), "default_interface": interface, "default_channel": channel}))
        else:
            print(st.describe())
            print(f"default CAN bus: --interface {interface} --channel {channel}")
        return 0 if (st.exists and st.is_can and st.up) else 1
    except HilError as exc:
        print(f"hil vcan {args.action}: {exc}", file=sys.stderr)
        return 1
