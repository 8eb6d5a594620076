# SPDX-License-Identifier: MIT
"""An impairment relay for UDP: a lossy, late, shuffled network between the edges and the host.

    python -m hal.impair --listen udp://127.0.0.1:6000 --to udp://127.0.0.1:5005 \\
        --loss 0.1 --duplicate 0.05 --reorder 0.05 --delay-ms 2 --jitter-ms 1 --corrupt 0.01

Edges send to the relay's address instead of the host's; it forwards every datagram to `to`
after deciding its fate, and the host's answers (clock sync, corrections) back to the edge that
sent, impaired the same way unless `replies` is off. Each edge gets its own upstream socket, so
the host sees one source per edge, as without the relay. It is what `tc netem` would do, in
user space (netem is not available in every rehearsal namespace), with a seeded generator: the
same seed and the same traffic give the same fates.

`fates` is the pure part: one datagram, a random generator and its arrival time in, the
copies to send and when out. `Relay` only moves bytes on its schedule. `blobcap-host demo
--impair ...` puts one between its edges and its host; `blobcap-host bench --impair` measures
the pose rate, accuracy and latency through it.
"""

from __future__ import annotations

import argparse
import dataclasses
import heapq
import itertools
import random
import select
import socket
import sys
import threading
import time
from dataclasses import dataclass

from hal.errors import BadURL, ConfigError

__all__ = ["ImpairConfig", "fates", "Relay", "parse_spec"]


@dataclass(frozen=True)
class ImpairConfig:
    """Probabilities are per datagram, in [0, 1]; times in milliseconds.

    loss: dropped. duplicate: sent twice (the copy `duplicate_gap_ms` later). reorder: held back
    `reorder_ms` more, so the datagrams after it overtake it. delay_ms, jitter_ms: every datagram
    waits delay_ms plus a uniform ±jitter_ms (never below 0). corrupt: one random byte flipped.
    replies: the host → edge direction is impaired too. seed: the generator's seed."""

    loss: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    reorder_ms: float = 20.0
    duplicate_gap_ms: float = 0.5
    replies: bool = True
    seed: int = 1

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"impairment {name} = {v!r}: a probability in [0, 1], e.g. {name}=0.1")
        for name in ("delay_ms", "jitter_ms", "reorder_ms", "duplicate_gap_ms"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 10_000.0:
                raise ConfigError(f"impairment {name} = {v!r}: milliseconds in [0, 10000]")

    @property
    def impaired(self) -> bool:
        return any((self.loss, self.duplicate, self.reorder, self.corrupt, self.delay_ms, self.jitter_ms))

    def describe(self) -> str:
        parts = [f"{n} {100 * getattr(self, n):g} %" for n in ("loss", "duplicate", "reorder", "corrupt")
                 if getattr(self, n)]
        if self.delay_ms or self.jitter_ms:
            parts.append(f"delay {self.delay_ms:g} ± {self.jitter_ms:g} ms")
        return ", ".join(parts) or "none"


def parse_spec(text: str) -> ImpairConfig:
    """``loss=0.1,duplicate=0.05,reorder=0.05,delay_ms=2`` -> ImpairConfig (ConfigError naming a
    bad key or value)."""
    fields = {f: t for f, t in ImpairConfig.__annotations__.items()}
    values: dict[str, object] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in fields:
            raise ConfigError(f"impairment {item!r}: expected KEY=VALUE with KEY one of {', '.join(fields)}")
        try:
            if key == "replies":
                values[key] = value.strip().lower() in ("1", "true", "yes", "on")
            elif key == "seed":
                values[key] = int(value)
            else:
                values[key] = float(value)
        except ValueError:
            raise ConfigError(f"impairment {item!r}: {value!r} is not a number") from None
    return ImpairConfig(**values)


def fates(data: bytes, rng: random.Random, config: ImpairConfig, t_ns: int) -> list[tuple[int, bytes]]:
    """What becomes of one datagram that arrived at `t_ns`: [(send_at_ns, bytes), ...] (empty:
    lost). Draws from `rng` in a fixed order, so a seeded generator repeats itself."""
    lost, dup, late, bad = (rng.random() < p for p in (config.loss, config.duplicate, config.reorder, config.corrupt))
    jitter = rng.uniform(-config.jitter_ms, config.jitter_ms)
    where = rng.randrange(len(data)) if data else 0
    flip = rng.randrange(1, 256)
    if lost:
        return []
    delay_ms = max(0.0, config.delay_ms + jitter) + (config.reorder_ms if late else 0.0)
    if bad and data:
        b = bytearray(data)
        b[where] ^= flip
        data = bytes(b)
    at = t_ns + round(delay_ms * 1e6)
    out = [(at, data)]
    if dup:
        out.append((at + round(config.duplicate_gap_ms * 1e6), data))
    return out


def _host_port(url: str) -> tuple[str, int]:
    if not url.startswith("udp://"):
        raise BadURL(f"impair: {url!r} is not udp://HOST:PORT")
    host, _, port = url[len("udp://"):].partition("?")[0].rpartition(":")
    try:
        return host.strip("[]"), int(port)
    except ValueError:
        raise BadURL(f"impair: {url!r} has no port (udp://HOST:PORT)") from None


class Relay:
    """The relay: bind `listen`, forward to `to` (both ``udp://HOST:PORT``). `start()` runs it on
    a thread, `run()` in the caller's; `stop()` ends it. `counts` says what it did."""

    def __init__(self, listen: str, to: str, config: ImpairConfig = ImpairConfig(), max_clients: int = 64) -> None:
        self.config = config
        self.rng = random.Random(config.seed)
        host, port = _host_port(listen)
        self.target = _host_port(to)
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._front.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
            self._front.bind((host, port))
        except OSError as exc:
            self._front.close()
            raise ConfigError(f"impair: cannot listen on {listen} ({exc.strerror})") from exc
        self._front.setblocking(False)
        self._up: dict[tuple[str, int], socket.socket] = {}    # client address -> its upstream socket
        self._client_of: dict[socket.socket, tuple[str, int]] = {}
        self._max_clients = max_clients
        self._queue: list[tuple[int, int, socket.socket, tuple[str, int] | None, bytes]] = []
        self._seq = itertools.count()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.counts = dict.fromkeys(("in", "out", "lost", "duplicated", "late", "corrupted", "replies"), 0)

    @property
    def address(self) -> tuple[str, int]:
        return self._front.getsockname()[:2]

    def _upstream(self, client: tuple[str, int]) -> socket.socket | None:
        up = self._up.get(client)
        if up is None:
            if len(self._up) >= self._max_clients:
                return None
            up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            up.setblocking(False)
            up.connect(self.target)
            self._up[client] = up
            self._client_of[up] = client
        return up

    def _schedule(self, data: bytes, now: int, sock: socket.socket, addr: tuple[str, int] | None,
                  impaired: bool) -> None:
        out = fates(data, self.rng, self.config, now) if impaired else [(now, data)]
        if not out:
            self.counts["lost"] += 1
        self.counts["duplicated"] += len(out) > 1
        for at, copy in out:
            self.counts["corrupted"] += copy != data
            self.counts["late"] += at - now >= self.config.reorder_ms * 1e6 > 0
            heapq.heappush(self._queue, (at, next(self._seq), sock, addr, copy))

    def _send_due(self, now: int) -> None:
        while self._queue and self._queue[0][0] <= now:
            _, _, sock, addr, data = heapq.heappop(self._queue)
            try:
                sock.send(data) if addr is None else sock.sendto(data, addr)
                self.counts["out"] += 1
            except OSError:
                pass   # a full buffer or a refused port: what the network would do too

    def run(self) -> None:
        while not self._stop.is_set():
            now = time.monotonic_ns()
            self._send_due(now)
            wait = 0.05 if not self._queue else max(0.0, (self._queue[0][0] - now) / 1e9)
            ready, _, _ = select.select([self._front, *self._client_of], [], [], min(wait, 0.05))
            now = time.monotonic_ns()
            for sock in ready:
                for _ in range(256):   # drain what is there, then send what is due
                    try:
                        data, addr = sock.recvfrom(65535)
                    except (BlockingIOError, ConnectionRefusedError):
                        break
                    if sock is self._front:
                        self.counts["in"] += 1
                        up = self._upstream(addr)
                        if up is not None:
                            self._schedule(data, now, up, None, True)
                    else:
                        self.counts["replies"] += 1
                        self._schedule(data, now, self._front, self._client_of[sock], self.config.replies)

    def start(self) -> "Relay":
        self._thread = threading.Thread(target=self.run, name="blobcap-impair", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for s in (self._front, *self._client_of):
            s.close()

    def __enter__(self) -> "Relay":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    import json
    import signal

    ap = argparse.ArgumentParser(prog="python -m hal.impair", description=__doc__.split("\n\n")[0])
    ap.add_argument("--listen", required=True, metavar="URL", help="where the edges send: udp://HOST:PORT")
    ap.add_argument("--to", required=True, metavar="URL", help="the host: udp://HOST:PORT")
    for name in ("loss", "duplicate", "reorder", "corrupt"):
        ap.add_argument(f"--{name}", type=float, default=0.0, metavar="P", help=f"{name} probability per datagram")
    for name in ("delay-ms", "jitter-ms", "reorder-ms", "duplicate-gap-ms"):
        ap.add_argument(f"--{name}", type=float, default=getattr(ImpairConfig, name.replace("-", "_")), metavar="MS")
    ap.add_argument("--no-replies", action="store_true", help="leave the host -> edge direction unimpaired")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--spec", metavar="SPEC", help="all settings at once, as `parse_spec` reads them "
                                                  "(loss=0.1,duplicate=0.05,...); replaces the options above")
    ap.add_argument("--json", action="store_true", help="say the port and, at the end, the counts as JSON lines "
                                                      "on stdout")
    args = ap.parse_args(argv)
    try:
        config = parse_spec(args.spec) if args.spec is not None else ImpairConfig(
            loss=args.loss, duplicate=args.duplicate, reorder=args.reorder, corrupt=args.corrupt,
            delay_ms=args.delay_ms, jitter_ms=args.jitter_ms, reorder_ms=args.reorder_ms,
            duplicate_gap_ms=args.duplicate_gap_ms, replies=not args.no_replies, seed=args.seed)
        relay = Relay(args.listen, args.to, config)
    except (ConfigError, BadURL) as exc:
        print(f"impair: {exc}", file=sys.stderr)
        return 1
    signal.signal(signal.SIGTERM, lambda *_: relay._stop.set())
    signal.signal(signal.SIGINT, lambda *_: relay._stop.set())
    host, port = relay.address
    if args.json:
        print(json.dumps({"port": port}), flush=True)
    print(f"impair: udp://{host}:{port} -> {args.to}: {config.describe()}", file=sys.stderr, flush=True)
    try:
        relay.run()
    finally:
        if args.json:
            print(json.dumps({"counts": relay.counts}), flush=True)
        print(f"impair: {relay.counts}", file=sys.stderr)
        relay.stop()
    return 0


class RelayProcess:
    """A `Relay` in a process of its own (``python -m hal.impair``: a network's impairment should
    not take the host's interpreter lock): `port` is where to send, `stop()` returns its counts.
    A plain child process, started and stopped like the edges, that says its port on its first
    line; nothing of it outlives `stop()`."""

    def __init__(self, to: str, config: ImpairConfig) -> None:
        import json
        import subprocess

        spec = ",".join(f"{k}={v}" for k, v in dataclasses.asdict(config).items())   # parse_spec reads it back
        args = [sys.executable, "-m", "hal.impair", "--listen", "udp://127.0.0.1:0", "--to", to, "--json",
                "--spec", spec]
        self._json = json
        self._proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
        line = self._proc.stdout.readline()   # its first line: where it listens (or nothing: it failed)
        try:
            self.port = int(json.loads(line)["port"])
        except (ValueError, KeyError, TypeError):
            self._proc.kill()
            _, err = self._proc.communicate()
            raise ConfigError(f"impair: the relay did not start ({' '.join(err.split()) or 'no output'})") from None

    def stop(self) -> dict[str, int]:
        import signal
        import subprocess

        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)
        try:
            out, _ = self._proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, _ = self._proc.communicate()
        for line in reversed(out.splitlines()):
            try:
                return dict(self._json.loads(line)["counts"])
            except (ValueError, KeyError, TypeError):
                continue
        return {}

    def __enter__(self) -> "RelayProcess":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


if __name__ == "__main__":
    raise SystemExit(main())
