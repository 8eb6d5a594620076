# SPDX-License-Identifier: MIT
"""`blobcap-host bench --flood`: the demo while one sender floods its UDP port.

The real demo (`host.demo.run.run_demo`: edge processes, signed UDP, the live host) runs for
`seconds`; `start_s` after its start instant a separate process sends `rate` datagrams a second
to the host's port for `flood_s`, from one address:

* ``garbage``: random bytes of random length (what a broken device or a scan sends);
* ``forged``: blob packets of our own format under camera 0's id with the rig's key id (public:
  every packet carries it) and a made-up tag, so each one costs the host a MAC: the worst a
  sender without the key can do.

It prints the pose rate before, during and after the flood (poses per second of capture time
in each window), the ratio during/before, the cameras declared dead, and how many flood
datagrams reached the host (the rest the kernel dropped when the socket buffer was full).
Machines here are shared: quote the ratio, and repeat.
"""

from __future__ import annotations

import multiprocessing
import os
import random
import re
import socket
import time
from typing import Any, Callable

from hal import auth, wire
from host.demo.run import DemoConfig, run_demo


def _flood(port: int, rate: int, seconds: float, kind: str, key_id: int, start_ns: int, out) -> None:
    """The flooding process: bursts every millisecond until `seconds` have passed from `start_ns`
    (CLOCK_MONOTONIC); puts (first_ns, last_ns, sent) on `out`."""
    rng = random.Random(7)
    if kind == "garbage":
        pool = [rng.randbytes(rng.randint(1, 1200)) for _ in range(512)]
    else:
        blobs = tuple(wire.Blob(b, wire.Status.TRACKED, 100.0, 100.0, 300, 300) for b in range(6))
        pool = []
        for k in range(512):
            data = bytearray(wire.encode(wire.BlobPacket(0, k, 2 ** 63 + k, 0, 0, 0, 640, 480, blobs)))
            data[52], data[53] = auth.TAG_SIZE, key_id
            pool.append(bytes(data) + rng.randbytes(auth.TAG_SIZE))   # CRC stale too: never reached
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setblocking(False)
    target = ("127.0.0.1", port)
    while time.monotonic_ns() < start_ns:
        time.sleep(0.001)
    first = time.monotonic_ns()
    end = first + round(seconds * 1e9)
    sent = 0
    burst = max(1, rate // 1000)
    tick = first
    while (now := time.monotonic_ns()) < end:
        for i in range(burst):
            try:
                sock.sendto(pool[(sent + i) & 511], target)
            except BlockingIOError:
                pass
        sent += burst
        tick += 1_000_000
        if tick > now:
            time.sleep((tick - now) / 1e9)
    out.put((first, time.monotonic_ns(), sent))


def _rate(poses, t0_ns: int, t1_ns: int) -> float:
    n = sum(1 for p in poses if t0_ns <= p.t_capture_ns < t1_ns)
    return n / ((t1_ns - t0_ns) / 1e9)


def flood(*, seconds: float = 14.0, start_s: float = 4.0, flood_s: float = 5.0, rate: int = 50_000,
          kind: str = "garbage", cameras: int = 4, say: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    if kind not in ("garbage", "forged"):
        raise ValueError(f"flood kind must be garbage or forged, not {kind!r}")
    ctx = multiprocessing.get_context("spawn")
    out = ctx.Queue()
    procs = []

    def progress(text: str) -> None:
        say(text)
        m = re.search(r"udp://127\.0\.0\.1:(\d+)", text)
        if text.startswith("live:") and m and not procs:
            key_id = auth.load(work_key()).key_id if kind == "forged" else 0
            start = time.monotonic_ns() + round(start_s * 1e9)
            proc = ctx.Process(target=_flood, args=(int(m.group(1)), rate, flood_s, kind, key_id, start, out),
                               daemon=True)
            proc.start()
            procs.append(proc)

    workdir = os.path.join(os.environ.get("TMPDIR", "/tmp"), f"blobcap-flood-{os.getpid()}")

    def work_key() -> str:
        return os.path.join(workdir, "rig.key")

    config = DemoConfig(cameras=cameras, seconds=seconds, render=None, workdir=workdir)
    try:
        result = run_demo(config, progress=progress)
    finally:
        for proc in procs:
            proc.join(flood_s + 10)
    if not procs:
        raise RuntimeError("the demo never went live: no flood was sent")
    first, last, sent = out.get(timeout=5)
    poses = result.poses
    t_start = poses[0].t_capture_ns if poses else first
    t_end = poses[-1].t_capture_ns if poses else last
    before = _rate(poses, t_start + 500_000_000, first)
    during = _rate(poses, first, last)
    after = _rate(poses, last + 2_000_000_000, t_end) if t_end > last + 2_500_000_000 else float("nan")
    packets = result.report.get("packets", {})
    return {"kind": kind, "rate_per_s": rate, "flood_s": (last - first) / 1e9, "flood_sent": sent,
            "poses_per_s": {"before": before, "during": during, "after": after},
            "ratio_during_before": during / before if before else float("nan"),
            "deaths": packets.get("deaths"), "datagrams_at_host": packets.get("datagrams"),
            "auth_failed": packets.get("auth_failed"), "malformed": packets.get("malformed"),
            "received": packets.get("received"), "lost": packets.get("lost")}


def format_flood(r: dict[str, Any]) -> str:
    p = r["poses_per_s"]
    return (f"flood ({r['kind']}, {r['rate_per_s']}/s for {r['flood_s']:.1f} s, {r['flood_sent']} sent from one "
            f"address): poses/s before {p['before']:.1f}, during {p['during']:.1f}, after {p['after']:.1f} "
            f"(during/before {r['ratio_during_before']:.2f}); cameras declared dead {r['deaths']}; "
            f"datagrams at the host {r['datagrams_at_host']} (refused by the key {r['auth_failed']}, malformed "
            f"{r['malformed']}); blob packets received {r['received']}, lost {r['lost']}")


def auth_cost(n: int = 20_000, repeats: int = 5) -> dict[str, Any]:
    """µs per blob packet (six blobs, 268 bytes signed) to sign and to verify with the rig key,
    and to refuse a forged one: medians of `repeats` runs of `n`."""
    import statistics

    key = auth.RigKey(bytes(range(32)), "bench key")
    blobs = tuple(wire.Blob(b, wire.Status.TRACKED, 100.0 + b, 80.0, 300, 300, 4.0, 0.0, 4.0) for b in range(6))
    plain = wire.encode(wire.BlobPacket(1, 7, (12345 << 32) | 7, 10**12, 10**12 + 5_000_000, 10**12 + 5_100_000,
                                        640, 480, blobs))
    signed = wire.sign(plain, key)
    forged = signed[:-1] + bytes([signed[-1] ^ 1])

    def timed(fn) -> float:
        runs = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(n):
                fn()
            runs.append((time.perf_counter() - t) / n * 1e6)
        return statistics.median(runs)

    def refuse() -> None:
        try:
            wire.verify(forged, key)
        except wire.AuthError:
            pass

    return {"sign_us": timed(lambda: wire.sign(plain, key)), "verify_us": timed(lambda: wire.verify(signed, key)),
            "refuse_forged_us": timed(refuse), "decode_us": timed(lambda: wire.decode(signed)),
            "bytes": len(signed)}


def format_auth(r: dict[str, Any]) -> str:
    return (f"rig key, per blob packet ({r['bytes']} bytes signed), median µs: sign {r['sign_us']:.2f}, verify "
            f"{r['verify_us']:.2f}, refuse a forged one {r['refuse_forged_us']:.2f} (decoding it: {r['decode_us']:.2f})")
