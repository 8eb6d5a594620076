# SPDX-License-Identifier: MIT
"""Rehearse a multi-PC rig on one machine: every edge process on its own simulated PC.

    check_available()                       # one-line BackendUnavailable when this machine cannot
    with Namespaces(4) as edges:            # four network + time namespaces, one veth pair each
        for edge in edges:
            argv = ["blobcap-edge", "run", "--host", f"udp://{edge.host_ip}:5005", ...]
            subprocess.Popen(argv, **edge.popen_kwargs())
    # closed: every namespace and veth device made is gone

An edge's "PC" is two kernel namespaces, so the rehearsal exercises what a real rig would and a
plain one-machine demo hides:

* **Its own network stack**: a network namespace named ``<prefix>-<pid>-<n>`` whose only
  interfaces are ``lo`` and ``eth0``. ``eth0`` is one end of a veth pair; the other end,
  ``<prefix[:4]><pid>-<n>`` (interface names have at most 15 characters), stays in the host's
  (root) namespace. The pair is a /30: the host is ``.1`` of it, the edge ``.2``, so the host sees
  each edge's datagrams come from that edge's own address, and an edge that sends to 127.0.0.1
  reaches its own loopback, not the host. The edge has no default route: only the host is
  reachable, as on a dedicated camera network.
* **Its own clocks**: a time namespace whose CLOCK_MONOTONIC (and CLOCK_BOOTTIME, so that boot
  time stays at or above monotonic time, as on any machine) runs `monotonic_offset_ns` ahead of
  the host's, by default hours, different per edge and with a sub-second part, so a host that
  mixes edge and host timestamps without estimating the offset is wrong by hours, not by nothing.

The owner's PID is in every name, so `remove_stale` can tell the leftovers of a process that died
(SIGKILL, a crash) from another live run's; `Namespaces` calls it before making its own.

Privileges: root, or CAP_NET_ADMIN, CAP_SYS_ADMIN and CAP_SYS_TIME; the ``ip`` command
(iproute2); Linux 5.6 or newer with time namespaces. `check_available` says which is missing.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import ipaddress
import json
import os
import re
import shlex
import shutil
import subprocess
import time
import weakref
from collections.abc import Callable, Iterator, Sequence
from typing import NoReturn
from dataclasses import dataclass
from pathlib import Path

from hal.errors import BackendUnavailable, ConfigError, DeviceError, DeviceNotFound

NETNS_DIR = Path("/run/netns")  # where `ip netns add` pins the namespaces it makes
SYS_NET_DIR = Path("/sys/class/net")  # the root namespace's interfaces (this process stays there)
TIMENS_OFFSETS = Path("/proc/self/timens_offsets")
LOCK_PATH = Path("/run/lock/blobcap-netns.lock")

CLONE_NEWTIME = 0x80
CLONE_NEWNET = 0x40000000
CLOCK_MONOTONIC = 1  # clock ids in timens_offsets
CLOCK_BOOTTIME = 7

EDGE_IFNAME = "eth0"  # the edge's end of its veth pair, inside its namespace: a PC's usual name
IFNAME_MAX_CHARS = 15  # IFNAMSIZ - 1
PAIR_PREFIX_LEN = 30  # one /30 per edge: network, host, edge, broadcast
MAX_EDGES = 64  # one /24 block holds 64 /30s
# The kernel refuses a time namespace whose clock would read below zero or above KTIME_SEC_MAX / 2.
MAX_CLOCK_NS = (2**63 - 1) // 10**9 // 2 * 10**9

_HOUR_NS = 3600 * 10**9
_STEP_NS = 137_250_000  # the default offsets' sub-second part grows by this per edge
_CAPS = {12: "CAP_NET_ADMIN", 21: "CAP_SYS_ADMIN", 25: "CAP_SYS_TIME"}
_PREFIX_RE = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,15}")


def _candidate_blocks() -> Iterator[ipaddress.IPv4Network]:
    """/24 blocks to carve the /30s from, least likely to be in use first.

    10.213/16 first; 172.29/16 and 192.168.213-255 for machines whose LAN or VPN takes all of
    10/8. All private (RFC 1918), so nothing on the internet is shadowed.
    """
    for first in ("10.213.0.0/16", "172.29.0.0/16"):
        yield from ipaddress.ip_network(first).subnets(new_prefix=24)
    for third in range(213, 256):
        yield ipaddress.ip_network(f"192.168.{third}.0/24")


# --- the `ip` command ------------------------------------------------------------------------

def _missing_ip(feature: str) -> str:
    return (f"{feature} needs the `ip` command (iproute2), which is not on PATH; "
            f"install it (apt-get install iproute2), or run without {feature}")


def _ip(*args: str) -> str:
    """Run ``ip ARGS`` and return its stdout; a failure is a DeviceError naming the command.

    Each `ip` runs in its own session, so a Ctrl-C at the terminal interrupts this process
    (which then cleans up) but not a half-done `ip` under it.
    """
    cmd = ["ip", *args]
    try:
        done = subprocess.run(cmd, capture_output=True, text=True, start_new_session=True)
    except FileNotFoundError as exc:
        raise BackendUnavailable(_missing_ip("isolation")) from exc
    if done.returncode != 0:
        why = " ".join(done.stderr.split()) or f"exit status {done.returncode}"
        raise DeviceError(f"`{shlex.join(cmd)}` failed: {why}")
    return done.stdout


def _ip_json(*args: str) -> list[dict]:
    out = _ip("-j", *args).strip()
    return json.loads(out) if out else []


# --- availability ----------------------------------------------------------------------------

def _effective_caps() -> int:
    """This process's effective capability bits (CapEff in /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("CapEff:"):
            return int(line.split()[1], 16)
    return 0


def check_available(feature: str = "--isolate") -> None:
    """Raise BackendUnavailable, one line saying what is missing and what to do, unless this
    process can make network and time namespaces. `feature` names what the user asked for."""
    caps = _effective_caps()
    missing = [name for bit, name in _CAPS.items() if not caps >> bit & 1]
    if missing and os.geteuid() != 0:
        raise BackendUnavailable(f"{feature} needs root (network and time namespaces); "
                                 f"run as root, or without {feature}")
    if missing:
        raise BackendUnavailable(f"{feature} needs {', '.join(missing)}, which this root process lacks "
                                 f"(a container without them?); grant them, or run without {feature}")
    if shutil.which("ip") is None:
        raise BackendUnavailable(_missing_ip(feature))
    if not Path("/proc/self/ns/net").exists():
        raise BackendUnavailable(f"{feature} needs a kernel with network namespaces (CONFIG_NET_NS); "
                                 f"run without {feature}")
    if not TIMENS_OFFSETS.exists():
        raise BackendUnavailable(f"{feature} needs a kernel with time namespaces (Linux 5.6+, CONFIG_TIME_NS): "
                                 f"{TIMENS_OFFSETS} is absent; run without {feature}")


# --- names -----------------------------------------------------------------------------------

def _check_prefix(prefix: str) -> None:
    if not _PREFIX_RE.fullmatch(prefix):
        raise ConfigError(f"namespace prefix {prefix!r}: expected a letter then up to 15 letters, "
                          "digits or underscores (the PID and index follow it after hyphens)")


def netns_name(prefix: str, pid: int, n: int) -> str:
    """The network namespace of edge slot `n` of process `pid`."""
    return f"{prefix}-{pid}-{n}"


def veth_name(prefix: str, pid: int, n: int) -> str:
    """The host-side veth of edge slot `n` of process `pid`: short, for the 15-character limit."""
    return f"{prefix[:4]}{pid}-{n}"


def _patterns(prefix: str) -> tuple[re.Pattern, re.Pattern]:
    """Regexes matching (netns, veth) names of any PID, capturing the PID and the slot."""
    return (re.compile(rf"{re.escape(prefix)}-(\d+)-(\d+)"), re.compile(rf"{re.escape(prefix[:4])}(\d+)-(\d+)"))


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _netns_names() -> list[str]:
    return [entry["name"] for entry in _ip_json("netns", "list")]


def _veth_names() -> list[str]:
    return [entry["ifname"] for entry in _ip_json("link", "show", "type", "veth")]


def _exists(kind: str, name: str) -> bool:
    return (NETNS_DIR / name).exists() if kind == "netns" else (SYS_NET_DIR / name).exists()


def _remove(kind: str, name: str) -> bool:
    """Delete a namespace or a host-side veth if it exists; True if this call removed it.

    Deleting a veth deletes its peer at once (synchronously); deleting a namespace destroys the
    devices in it a moment later, so veths go first and `close` returns with them gone.
    """
    if not _exists(kind, name):
        return False
    try:
        _ip(*(("netns", "delete", name) if kind == "netns" else ("link", "delete", name)))
    except DeviceError:
        if _exists(kind, name):
            raise
        return False  # someone else removed it between the check and ours
    return True


@contextlib.contextmanager
def _machine_lock() -> Iterator[None]:
    """Serialise namespace bookkeeping between processes: address choice and slot names are
    decided from what exists, so two runs starting together must not decide at once."""
    with open(LOCK_PATH, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _remove_stale_unlocked(prefix: str) -> int:
    netns_re, veth_re = _patterns(prefix)
    removed = 0
    for kind, names, pattern in (("veth", _veth_names(), veth_re), ("netns", _netns_names(), netns_re)):
        for name in names:
            m = pattern.fullmatch(name)
            if m and not _alive(int(m[1])):
                removed += _remove(kind, name)
    return removed


def remove_stale(prefix: str = "blobcap") -> int:
    """Delete the namespaces and host-side veths named for `prefix` whose owner PID is not alive.

    Returns how many namespaces and devices it deleted. For a process that died without closing
    its `Namespaces` (SIGKILL, a crash, a power cut needs nothing: namespaces do not survive a
    reboot). A recycled PID hides its predecessor's leftovers until that process ends too.
    """
    _check_prefix(prefix)
    with _machine_lock():
        return _remove_stale_unlocked(prefix)


# --- addresses -------------------------------------------------------------------------------

def _used_networks() -> list[ipaddress.IPv4Network]:
    """Every IPv4 network this machine has an address in or a route to (default route excepted)."""
    used = []
    for link in _ip_json("-4", "addr", "show"):
        for info in link.get("addr_info", []):
            used.append(ipaddress.ip_network(f"{info['local']}/{info['prefixlen']}", strict=False))
    for route in _ip_json("-4", "route", "show"):
        if route.get("dst", "default") != "default":
            used.append(ipaddress.ip_network(route["dst"], strict=False))
    return used


def _free_block() -> ipaddress.IPv4Network:
    used = _used_networks()
    for block in _candidate_blocks():
        if not any(block.overlaps(net) for net in used):
            return block
    raise DeviceError("no free private /24 for the edges' veth pairs: 10.213/16, 172.29/16 and "
                      "192.168.213-255 all overlap this machine's addresses or routes (ip -4 addr; ip -4 route)")


# --- offsets ---------------------------------------------------------------------------------

def default_offsets_ns(count: int) -> list[int]:
    """Edge k's clock runs (k+1) hours plus k·137.25 ms ahead of the host's: hours apart, so a
    mix-up is unmistakable, with a sub-second part, so an estimator that only finds whole seconds
    shows its error."""
    return [(k + 1) * _HOUR_NS + k * _STEP_NS for k in range(count)]


def _check_offsets(offsets_ns: Sequence[int], count: int) -> list[int]:
    offsets = list(offsets_ns)
    if len(offsets) != count:
        raise ConfigError(f"{len(offsets)} clock offsets for {count} edges: give one per edge")
    now_ns = time.monotonic_ns()
    for k, off in enumerate(offsets):
        if not isinstance(off, int) or isinstance(off, bool):
            raise ConfigError(f"edge {k}: clock offset {off!r} is not an integer number of nanoseconds")
        if now_ns + off <= 0:
            raise ConfigError(f"edge {k}: a clock offset of {off / 1e9:.3f} s would put its CLOCK_MONOTONIC "
                              f"below zero (the host's reads {now_ns / 1e9:.3f} s since boot); use an offset "
                              f"above -{now_ns / 1e9:.3f} s")
        if now_ns + off >= MAX_CLOCK_NS:
            raise ConfigError(f"edge {k}: a clock offset of {off / 1e9:.0f} s is beyond the kernel's limit "
                              f"(CLOCK_MONOTONIC below {MAX_CLOCK_NS // 10**9} s)")
    return offsets


# --- entering the namespaces -----------------------------------------------------------------

def _enter_fn(netns: str, monotonic_offset_ns: int) -> Callable[[], None]:
    """A preexec function moving the child into `netns` and into a new time namespace.

    Why setns in a preexec rather than an ``ip netns exec NAME`` prefix: the time namespace needs
    code between fork and exec anyway (the unshare binary takes whole seconds only), so entering
    the network namespace there too is one syscall more; the caller's argv stays its own (a
    missing program is reported as itself, not as ``ip``), the child needs no `ip` at run time,
    and no mount namespace or /sys remount is added beyond what a PC differs by. (The child's
    /sys/class/net therefore still lists the host's interfaces; its sockets and routes are its own.)

    Everything is prepared here, in the parent: the child, between fork and exec, only makes the
    system calls. A failure there writes one line to the child's stderr and raises, so Popen
    raises SubprocessError.
    """
    path = NETNS_DIR / netns
    if not path.exists():
        raise DeviceNotFound(f"network namespace {netns} does not exist (closed already?)")
    libc = ctypes.CDLL(None, use_errno=True)
    setns, unshare = libc.setns, libc.unshare
    path_s = str(path)
    secs, nsecs = divmod(monotonic_offset_ns, 10**9)  # seconds may be negative, nanoseconds not
    offsets = f"{CLOCK_MONOTONIC} {secs} {nsecs}\n{CLOCK_BOOTTIME} {secs} {nsecs}\n".encode()
    timens_s = str(TIMENS_OFFSETS)

    def fail(step: str, errno: int) -> NoReturn:
        msg = f"blobcap isolation: {step} failed in the child: {os.strerror(errno)}\n"
        with contextlib.suppress(OSError):
            os.write(2, msg.encode())
        raise OSError(errno, f"{step}: {os.strerror(errno)}")

    def enter() -> None:
        try:
            fd = os.open(path_s, os.O_RDONLY | os.O_CLOEXEC)
        except OSError as exc:
            fail(f"open {path_s}", exc.errno or 0)
        try:
            if setns(fd, CLONE_NEWNET) != 0:
                fail(f"setns({path_s})", ctypes.get_errno())
        finally:
            os.close(fd)
        if unshare(CLONE_NEWTIME) != 0:
            fail("unshare(CLONE_NEWTIME)", ctypes.get_errno())
        # The new time namespace is for this process's next exec and children; its offsets can be
        # set only until a process is in it, i.e. now. One write sets both clocks.
        try:
            fd = os.open(timens_s, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            fail(f"open {timens_s}", exc.errno or 0)
        try:
            os.write(fd, offsets)
        except OSError as exc:
            fail(f"write {offsets!r} to {timens_s}", exc.errno or 0)
        finally:
            os.close(fd)

    return enter


@dataclass(frozen=True)
class Isolated:
    """One edge's simulated PC: where it lives, how it is reached, and how far its clock is off."""

    name: str  # the network namespace's name (`ip -n NAME ...`)
    host_ip: str  # the host's address on this edge's veth pair: where the edge sends
    edge_ip: str  # the edge's own address, the source of its datagrams as the host sees them
    monotonic_offset_ns: int  # edge CLOCK_MONOTONIC minus host CLOCK_MONOTONIC, exactly
    host_veth: str  # the host-side veth (for tc netem delay/loss, tcpdump -i, counters)

    def popen_kwargs(self, preexec: Callable[[], None] | None = None) -> dict:
        """Keyword arguments for subprocess.Popen that run the child on this edge's PC.

        `preexec`, if given, runs first in the child (so a parent-death signal is armed before
        anything here can fail), then the child enters the network namespace and a new time
        namespace, which its program is in from exec on.
        """
        enter = _enter_fn(self.name, self.monotonic_offset_ns)
        if preexec is None:
            return {"preexec_fn": enter}

        def chained() -> None:
            preexec()
            enter()

        return {"preexec_fn": chained}


def _delete_all(made: list[tuple[str, str]], owner_pid: int) -> None:
    """Delete what a Namespaces made, newest first, finishing even through Ctrl-C.

    Runs once (weakref.finalize), from `close` or at interpreter exit; a forked child that exits
    normally leaves its parent's namespaces alone.
    """
    if os.getpid() != owner_pid:
        return
    interrupted: BaseException | None = None
    failures: list[str] = []
    for kind, name in sorted(reversed(made), key=lambda item: item[0] != "veth"):
        while True:
            try:
                _remove(kind, name)
                break
            except KeyboardInterrupt as exc:  # cleanup must finish: retry, re-raise afterwards
                interrupted = exc
            except DeviceError as exc:
                failures.append(str(exc))
                break
    made.clear()
    if interrupted is not None:
        raise interrupted
    if failures:
        raise DeviceError(f"isolation cleanup left {len(failures)} behind: {'; '.join(failures)}")


class Namespaces:
    """`count` simulated edge PCs: network namespaces joined to the host by veth pairs, and the
    time offsets their processes get. A context manager; `close` deletes everything it made.

    Made in the constructor (like opening a device): if that fails part way, or Ctrl-C arrives,
    what was made is deleted before the error propagates.
    """

    def __init__(self, count: int, offsets_ns: Sequence[int] | None = None, *, prefix: str = "blobcap") -> None:
        _check_prefix(prefix)
        if not 1 <= count <= MAX_EDGES:
            raise ConfigError(f"{count} isolated edges: expected 1 to {MAX_EDGES}")
        offsets = _check_offsets(default_offsets_ns(count) if offsets_ns is None else offsets_ns, count)
        check_available()
        self.prefix = prefix
        self.edges: list[Isolated] = []
        self._made: list[tuple[str, str]] = []
        self._finalizer = weakref.finalize(self, _delete_all, self._made, os.getpid())
        try:
            with _machine_lock():
                _remove_stale_unlocked(prefix)
                block = _free_block()
                for k, n in enumerate(self._free_slots(count)):
                    self.edges.append(self._make_edge(n, block[4 * k + 1], block[4 * k + 2], offsets[k]))
        except BaseException as exc:
            try:
                self.close()
            except BaseException as cleanup_exc:  # report it, but the first error is the story
                exc.add_note(f"and cleaning up failed: {cleanup_exc}")
            raise

    def _free_slots(self, count: int) -> list[int]:
        """The lowest `count` slot numbers no namespace or veth of this process is using, so names
        stay short and a second Namespaces in the same process does not collide with the first."""
        netns_re, veth_re = _patterns(self.prefix)
        pid = os.getpid()
        taken = set()
        for names, pattern in ((_netns_names(), netns_re), (_veth_names(), veth_re)):
            for name in names:
                m = pattern.fullmatch(name)
                if m and int(m[1]) == pid:
                    taken.add(int(m[2]))
        slots = [n for n in range(count + len(taken)) if n not in taken][:count]
        too_long = veth_name(self.prefix, pid, slots[-1])
        if len(too_long) > IFNAME_MAX_CHARS:
            raise ConfigError(f"veth name {too_long!r} exceeds {IFNAME_MAX_CHARS} characters; close other "
                              "Namespaces of this process first")
        return slots

    def _create(self, kind: str, name: str, *args: str) -> None:
        """Run an `ip` command that makes `name`, recording it for cleanup even if Ctrl-C lands
        just as `ip` finished; a refused command made nothing (and may name someone else's)."""
        try:
            _ip(*args)
        except DeviceError:
            raise
        except BaseException:
            if _exists(kind, name):
                self._made.append((kind, name))
            raise
        self._made.append((kind, name))

    def _make_edge(self, n: int, host_ip: ipaddress.IPv4Address, edge_ip: ipaddress.IPv4Address,
                   offset_ns: int) -> Isolated:
        pid = os.getpid()
        ns, veth = netns_name(self.prefix, pid, n), veth_name(self.prefix, pid, n)
        self._create("netns", ns, "netns", "add", ns)
        # The peer is made straight inside the namespace: no moment with both ends in the root.
        self._create("veth", veth, "link", "add", veth, "type", "veth", "peer", "name", EDGE_IFNAME, "netns", ns)
        _ip("addr", "add", f"{host_ip}/{PAIR_PREFIX_LEN}", "dev", veth)
        _ip("link", "set", veth, "up")
        _ip("-n", ns, "addr", "add", f"{edge_ip}/{PAIR_PREFIX_LEN}", "dev", EDGE_IFNAME)
        _ip("-n", ns, "link", "set", EDGE_IFNAME, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        return Isolated(ns, str(host_ip), str(edge_ip), offset_ns, veth)

    def __enter__(self) -> list[Isolated]:
        return self.edges

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Delete every namespace and veth this made; idempotent. When it returns, the devices are
        gone from `ip link` and the namespaces from `ip netns` (the kernel may still be freeing
        the network stacks behind them)."""
        self._finalizer()
