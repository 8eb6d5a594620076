# SPDX-License-Identifier: MIT
"""hal.netns: each edge on its own simulated PC (network + time namespace), on this machine.

The tests that make namespaces need root and skip with check_available's reason otherwise. They
use their own prefix, so a demo running beside them keeps its namespaces, and wait for readiness
by reading the child's output, never by sleeping.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import socket
import subprocess
import sys
import time

import pytest

from helpers import REPO, unprivileged_argv

from hal import netns
from hal.errors import BackendUnavailable, ConfigError, DeviceError, HalError
from hal.netns import Namespaces, check_available, default_offsets_ns, remove_stale

PREFIX = "bctest"
# remove_stale's count is exact only if no concurrent test run (same prefix, other PID) removes
# the same fake leftovers first: that test gets a prefix of its own, four characters so that the
# veth names (which keep the first four) differ too.
OWN_PREFIX = "t" + "".join(chr(97 + os.getpid() // 26**i % 26) for i in range(3))
HANG_GUARD_S = 60  # only so a broken network fails instead of hanging; never a speed limit

# The child: report the clock and the namespace it sees, show that 127.0.0.1 is its own loopback
# (nothing listens on the test's port there), then send to the host and wait for its reply.
CHILD = r"""
import os, socket, sys, time
print("monotonic_ns", time.monotonic_ns(), flush=True)
print("offsets", open("/proc/self/timens_offsets").read().replace("\n", ";"), flush=True)
print("interfaces", ",".join(sorted(name for _, name in socket.if_nameindex())), flush=True)
print("chained", os.environ.get("CHAINED"), flush=True)
host_ip, port = sys.argv[1], int(sys.argv[2])
lo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
lo.settimeout(%d)
lo.connect(("127.0.0.1", port))
lo.send(b"via loopback")
try:
    lo.recv(64)
    print("loopback answered", flush=True)
except ConnectionRefusedError:
    print("loopback refused", flush=True)
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.settimeout(%d)
s.sendto(b"hello from " + sys.argv[3].encode(), (host_ip, port))
print("reply", s.recv(64).decode(), flush=True)
""" % (HANG_GUARD_S, HANG_GUARD_S)


@pytest.fixture
def privileged() -> None:
    try:
        check_available()
    except HalError as exc:
        pytest.skip(f"cannot make namespaces here: {exc}")


def leftovers(pid: int, prefix: str = PREFIX) -> list[str]:
    """Namespaces and links of `prefix` owned by `pid`."""
    netns_re, veth_re = netns._patterns(prefix)
    names = [e["name"] for e in json.loads(subprocess.run(["ip", "-j", "netns", "list"], capture_output=True,
                                                           text=True, check=True).stdout or "[]")]
    names += [e["ifname"] for e in json.loads(subprocess.run(["ip", "-j", "link", "show"], capture_output=True,
                                                              text=True, check=True).stdout or "[]")]
    return [n for n in names if (m := netns_re.fullmatch(n) or veth_re.fullmatch(n)) and int(m[1]) == pid]


def wait_gone(pid: int, prefix: str = PREFIX) -> list[str]:
    """Poll until nothing of `pid` is left (namespace removal is asynchronous); what is left."""
    deadline = time.monotonic() + HANG_GUARD_S
    while (left := leftovers(pid, prefix)) and time.monotonic() < deadline:
        time.sleep(0.01)      # the polling interval inside the deadline (kept: it returns what is left)
    return left


def dead_pid() -> int:
    child = subprocess.Popen(["true"])
    child.wait()
    with pytest.raises(ProcessLookupError):
        os.kill(child.pid, 0)
    return child.pid


def readline(proc: subprocess.Popen, key: str) -> str:
    line = proc.stdout.readline()
    assert line.startswith(key + " "), (line, proc.stderr.read() if proc.poll() is not None else "")
    return line[len(key) + 1:].rstrip("\n")


def run_edge(edge: netns.Isolated, sock: socket.socket) -> dict:
    """Start the child on `edge`'s PC and talk to it; what it reported and what the host saw."""
    port = sock.getsockname()[1]
    t_before_ns = time.monotonic_ns()
    proc = subprocess.Popen([sys.executable, "-c", CHILD, edge.host_ip, str(port), edge.name],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **edge.popen_kwargs(preexec=lambda: os.environ.__setitem__("CHAINED", "1")))
    try:
        got = {"child_ns": int(readline(proc, "monotonic_ns")), "t_before_ns": t_before_ns,
               "t_after_ns": time.monotonic_ns()}
        got["offsets"] = readline(proc, "offsets")
        got["interfaces"] = readline(proc, "interfaces")
        got["chained"] = readline(proc, "chained")
        got["loopback"] = readline(proc, "loopback")
        assert select.select([sock], [], [], HANG_GUARD_S)[0], "no datagram from the edge"
        got["data"], got["source"] = sock.recvfrom(64)
        sock.sendto(b"ack", got["source"])
        got["reply"] = readline(proc, "reply")
        assert proc.wait() == 0, proc.stderr.read()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    return got


def test_two_edges_have_their_own_network_and_clock(privileged):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, Namespaces(2, prefix=PREFIX) as edges:
        sock.bind(("0.0.0.0", 0))  # as the host must: the edges reach it on their veth addresses
        results = [run_edge(edge, sock) for edge in edges]
        sock.setblocking(False)
        with pytest.raises(BlockingIOError):  # nothing came in over the loopback
            sock.recvfrom(64)

    assert wait_gone(os.getpid()) == []
    assert edges[0].monotonic_offset_ns != edges[1].monotonic_offset_ns
    assert len({e.host_ip for e in edges} | {e.edge_ip for e in edges}) == 4
    for edge, got in zip(edges, results):
        # Edge and host clocks are the same clock shifted by exactly the offset: the child's
        # reading, shifted back, falls between the test's readings around it.
        assert got["t_before_ns"] <= got["child_ns"] - edge.monotonic_offset_ns <= got["t_after_ns"]
        secs, nsecs = divmod(edge.monotonic_offset_ns, 10**9)
        rows = [row.split() for row in got["offsets"].split(";") if row]
        assert rows == [["monotonic", str(secs), str(nsecs)], ["boottime", str(secs), str(nsecs)]]
        assert got["interfaces"] == "eth0,lo"
        assert got["chained"] == "1"  # the caller's preexec ran too
        assert got["loopback"] == "refused"  # 127.0.0.1 inside is the namespace's own
        assert got["source"][0] == edge.edge_ip
        assert got["data"] == b"hello from " + edge.name.encode()
        assert got["reply"] == "ack"
        assert len(edge.host_veth) <= netns.IFNAME_MAX_CHARS


def test_negative_sub_second_offset(privileged):
    """Seconds negative, nanoseconds positive, as timens_offsets wants them."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock, \
            Namespaces(1, offsets_ns=[-250_000_001], prefix=PREFIX) as (edge,):
        sock.bind(("0.0.0.0", 0))
        got = run_edge(edge, sock)
    assert got["offsets"].split(";")[0].split() == ["monotonic", "-1", "749999999"]
    assert got["t_before_ns"] <= got["child_ns"] + 250_000_001 <= got["t_after_ns"]


def test_default_offsets_are_hours_apart_with_a_sub_second_part():
    offsets = default_offsets_ns(4)
    assert offsets[0] == 3600 * 10**9
    assert all(b - a >= 3600 * 10**9 for a, b in zip(offsets, offsets[1:]))
    assert len({o % 10**9 for o in offsets[1:]}) == 3 and all(o % 10**9 for o in offsets[1:])


def test_offset_below_boot_is_refused_before_anything_is_made():
    too_negative = -(time.monotonic_ns() + 3600 * 10**9)
    with pytest.raises(ConfigError, match="below zero") as info:
        Namespaces(2, offsets_ns=[0, too_negative], prefix=PREFIX)
    assert "\n" not in str(info.value)
    with pytest.raises(ConfigError, match="one per edge"):
        Namespaces(2, offsets_ns=[0], prefix=PREFIX)


def test_names_fit_the_interface_name_limit_for_any_pid():
    pid_limit = 4194304  # PID_MAX_LIMIT: no kernel hands out larger PIDs
    assert len(netns.veth_name("blobcap", pid_limit, 99)) <= netns.IFNAME_MAX_CHARS


# The first edge's namespace, the second edge's veth pair, the very last step.
@pytest.mark.parametrize("command, occurrence", [("netns add", 1), ("link add", 2), ("lo up", 2)])
@pytest.mark.parametrize("error", [DeviceError, KeyboardInterrupt])
def test_creation_failing_half_way_leaves_nothing(privileged, monkeypatch, command, occurrence, error):
    """`ip` refusing (that call made nothing), or Ctrl-C just after `ip` made something."""
    real_ip, seen = netns._ip, []

    def flaky_ip(*args):
        hit = command in " ".join(args) and len(seen) + 1 == occurrence
        if command in " ".join(args):
            seen.append(args)
        if hit and error is DeviceError:
            raise DeviceError("`ip ...` failed: injected")
        out = real_ip(*args)
        if hit:
            raise error()
        return out

    monkeypatch.setattr(netns, "_ip", flaky_ip)
    with pytest.raises(error):
        Namespaces(2, prefix=PREFIX)
    monkeypatch.setattr(netns, "_ip", real_ip)
    assert wait_gone(os.getpid()) == []


def test_close_is_idempotent_and_removes_everything(privileged):
    spaces = Namespaces(3, prefix=PREFIX)
    assert len(leftovers(os.getpid())) == 6
    again = Namespaces(1, prefix=PREFIX)  # a second set in the same process takes other names
    assert again.edges[0].name not in {e.name for e in spaces.edges}
    assert again.edges[0].host_ip not in {e.host_ip for e in spaces.edges}
    spaces.close()
    spaces.close()
    again.close()
    assert wait_gone(os.getpid()) == []
    with pytest.raises(HalError, match="does not exist"):
        spaces.edges[0].popen_kwargs()


def make_leftovers(pid: int, prefix: str = PREFIX) -> None:
    """What a killed run leaves: a namespace with its veth, a lone veth pair, a bare namespace."""
    ns0, ns2 = netns.netns_name(prefix, pid, 0), netns.netns_name(prefix, pid, 2)
    for cmd in (["netns", "add", ns0], ["link", "add", netns.veth_name(prefix, pid, 0), "type", "veth", "peer",
                                        "name", "eth0", "netns", ns0],
                ["link", "add", netns.veth_name(prefix, pid, 1), "type", "veth", "peer", "name", f"bct{pid}p"],
                ["netns", "add", ns2]):
        subprocess.run(["ip", *cmd], check=True, capture_output=True)


def test_remove_stale_removes_a_dead_pids_leftovers_only(privileged):
    pid = dead_pid()
    with Namespaces(1, prefix=OWN_PREFIX) as (live,):
        make_leftovers(pid, OWN_PREFIX)
        assert len(leftovers(pid, OWN_PREFIX)) == 4
        assert remove_stale(OWN_PREFIX) == 4
        assert wait_gone(pid, OWN_PREFIX) == []
        assert remove_stale(OWN_PREFIX) == 0
        assert os.path.exists(f"/run/netns/{live.name}")  # a live owner's are kept
    assert wait_gone(os.getpid(), OWN_PREFIX) == []


def test_namespaces_removes_stale_ones_first(privileged):
    pid = dead_pid()
    make_leftovers(pid)
    with Namespaces(1, prefix=PREFIX):
        assert leftovers(pid) == []


def test_ip_errors_are_one_line_with_the_command(privileged):
    with pytest.raises(DeviceError) as info:
        netns._ip("link", "delete", "bctest-none")
    assert "\n" not in str(info.value)
    assert "`ip link delete bctest-none` failed:" in str(info.value)
    assert "bctest-none" in str(info.value).split("failed:")[1]


def test_missing_ip_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(netns, "_effective_caps", lambda: (1 << 41) - 1)
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(BackendUnavailable, match=r"needs the `ip` command \(iproute2\)") as info:
        check_available()
    assert "\n" not in str(info.value)
    with pytest.raises(BackendUnavailable, match="iproute2"):
        netns._ip("link")


def test_not_root_is_one_line(monkeypatch):
    monkeypatch.setattr(netns, "_effective_caps", lambda: 0)
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(BackendUnavailable) as info:
        check_available()
    assert str(info.value) == ("--isolate needs root (network and time namespaces); "
                               "run as root, or without --isolate")
    monkeypatch.setattr(os, "geteuid", lambda: 0)  # root in a container without the capabilities
    with pytest.raises(BackendUnavailable, match="CAP_NET_ADMIN, CAP_SYS_ADMIN, CAP_SYS_TIME"):
        check_available()


def test_kernel_without_time_namespaces_is_one_line(monkeypatch, tmp_path):
    monkeypatch.setattr(netns, "_effective_caps", lambda: (1 << 41) - 1)
    monkeypatch.setattr(netns, "TIMENS_OFFSETS", tmp_path / "timens_offsets")
    if shutil.which("ip") is None:
        pytest.skip("no `ip` here, which check_available reports first")
    with pytest.raises(BackendUnavailable, match=r"time namespaces \(Linux 5.6\+"):
        check_available()


def test_a_real_unprivileged_process_gets_the_one_line(privileged):
    code = "from hal.netns import check_available as c; c()"
    done = subprocess.run([*unprivileged_argv(), sys.executable, "-c", code], capture_output=True, text=True,
                          cwd="/", env={"PATH": os.environ.get("PATH", ""), "PYTHONPATH": str(REPO)})
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1] == ("hal.errors.BackendUnavailable: --isolate needs root (network "
                                                    "and time namespaces); run as root, or without --isolate")
