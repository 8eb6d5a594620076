# SPDX-License-Identifier: MIT
"""Clock sync: the offset/drift estimate against simulated clocks, the edge client against the
host's real answering code, and the whole exchange over UDP on loopback."""

from __future__ import annotations

import logging
import random
import threading

import pytest

from hal import wire
from hal.clock import IDENTITY, ClockModel, FakeClock, SyncState, domain_id
from hal.clocksync import EstimatorConfig, Exchange, OffsetEstimator, SyncClient, SyncConfig
from hal.link import open_receiver, open_sender
from host.receiver import Receiver, ReceiverConfig

HOURS = 3_600_000_000_000


class SimPath:
    """Two clocks and the network between them. True relation: host = edge + offset + drift·edge.
    Each leg takes base + exponential jitter (+ a rare spike); `asym_us` is added to the edge→host
    leg only (a path asymmetry the exchange cannot see)."""

    def __init__(self, offset_ns: int, drift: float, *, seed: int = 0, base_us: float = 40.0, jitter_us: float = 30.0,
                 spike_p: float = 0.05, spike_ms: float = 3.0, asym_us: float = 0.0) -> None:
        self.offset_ns, self.drift = offset_ns, drift
        self.rng = random.Random(seed)
        self.base_us, self.jitter_us, self.spike_p, self.spike_ms, self.asym_us = base_us, jitter_us, spike_p, spike_ms, asym_us
        self.extra_ns = 0.0   # added to both legs while set (congestion)

    def host_of(self, t_edge_ns: float) -> int:
        return round(t_edge_ns + self.offset_ns + self.drift * t_edge_ns)

    def leg_ns(self) -> float:
        d = (self.base_us + self.rng.expovariate(1 / self.jitter_us)) * 1e3 + self.extra_ns
        if self.rng.random() < self.spike_p:
            d += self.rng.uniform(0, self.spike_ms * 1e6)
        return d

    def exchange(self, t0_ns: int, host_busy_ns: int = 20_000) -> Exchange:
        """One exchange started at edge time t0: (t0, t1, t2, t3)."""
        d1 = self.leg_ns() + self.asym_us * 1e3
        d2 = self.leg_ns()
        t1 = self.host_of(t0_ns + d1)
        t2 = t1 + host_busy_ns
        t3 = round(t0_ns + d1 + host_busy_ns / (1 + self.drift) + d2)
        return Exchange(t0_ns, t1, t2, t3)


def run_estimator(path: SimPath, seconds: float, *, fast_hz: float = 20.0, slow_hz: float = 5.0,
                  start_ns: int = 10**12, config: EstimatorConfig | None = None):
    """Exchanges at the SyncClient's schedule; yields (seconds since start, error ns at t3, model)."""
    est = OffsetEstimator(config)
    t = float(start_ns)
    while t < start_ns + seconds * 1e9:
        ex = path.exchange(round(t))
        est.add(ex)
        model = est.model()
        yield (ex.t3_ns - start_ns) / 1e9, model.to_host(ex.t3_ns) - path.host_of(ex.t3_ns), model
        t += 1e9 / (fast_hz if t - start_ns < 2e9 else slow_hz)


@pytest.mark.parametrize("drift_ppm", [0.0, 100.0, -100.0, 35.0])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_edge_clock_hours_away_and_drifting_is_found_to_a_fifth_of_a_millisecond_within_two_seconds(drift_ppm, seed):
    path = SimPath(3 * HOURS + 123_456_789, drift_ppm * 1e-6, seed=seed)
    rows = list(run_estimator(path, 60.0))
    first = [r for r in rows if 0.3 <= r[0] <= 2.0]
    assert max(abs(err) for _, err, _ in first) <= 200_000
    later = [r for r in rows if r[0] > 5.0]
    assert max(abs(err) for _, err, _ in later) <= 50_000
    final = rows[-1][2]
    assert final.state == SyncState.DRIFT
    assert final.drift_ppm == pytest.approx(drift_ppm, abs=2.0)
    # The stated bound holds for (nearly) every estimate: it is what the console shows.
    inside = sum(abs(err) <= m.uncertainty_ns for _, err, m in rows if _ > 0.3)
    assert inside / sum(1 for r in rows if r[0] > 0.3) >= 0.95


def test_an_asymmetric_path_costs_half_the_asymmetry_and_the_bound_covers_it():
    path = SimPath(-2 * HOURS, 20e-6, seed=4, asym_us=300.0)
    rows = list(run_estimator(path, 20.0))
    _, err, model = rows[-1]
    assert err == pytest.approx(150_000, abs=30_000)     # the exchange cannot see it: θ is off by δ/2
    assert abs(err) <= model.uncertainty_ns


def test_a_burst_of_queueing_does_not_move_the_estimate():
    path = SimPath(HOURS, 50e-6, seed=5)
    est = OffsetEstimator()
    t, errors = 10**12, []
    for k in range(600):                      # 30 s at 20 exchanges/s
        path.extra_ns = 4e6 if 200 <= k < 300 else 0.0   # 5 s with every leg 4 ms slower
        ex = path.exchange(t)
        est.add(ex)
        errors.append(est.model().to_host(ex.t3_ns) - path.host_of(ex.t3_ns))
        t += 50_000_000
    assert max(abs(e) for e in errors[40:]) <= 100_000


def test_estimator_rejects_impossible_exchanges_and_forgets_old_ones():
    est = OffsetEstimator(EstimatorConfig(window_s=5.0, bin_s=0.5))
    assert not est.add(Exchange(100, 50, 60, 90))            # negative round trip
    assert not est.add(Exchange(0, 10, 20, 10**12))          # longer than max_rtt_ms
    assert est.model() is IDENTITY and est.rejected == 2
    for k in range(200):                                      # 20 s, one every 0.1 s
        t0 = 10**12 + k * 100_000_000
        est.add(Exchange(t0, t0 + 7_000 + 50_000, t0 + 7_000 + 60_000, t0 + 110_000))
    m = est.model()
    assert m.offset_ns == 7_000 and m.samples <= 11          # only the last 5 s of bins kept
    est.reset()
    assert est.model() is IDENTITY


def test_clock_model_maps_both_ways_to_the_nanosecond():
    m = ClockModel(offset_ns=-5 * HOURS - 17, t_ref_ns=123_456_789_000, drift=-87e-6, state=SyncState.DRIFT)
    for t in (0, 10**9, 123_456_789_000, 7 * HOURS, 40 * HOURS):
        assert m.to_edge(m.to_host(t)) == t
        assert abs(m.to_host(m.to_edge(t)) - t) <= 1


# -- the edge client against the host's answering code -------------------------------------------


class Wire:
    """Stands between a SyncClient and a host Receiver: carries each request over a SimPath,
    lets the real Receiver answer it at the simulated host instant, and carries the reply back."""

    def __init__(self, path: SimPath, edge_clock: FakeClock, receiver_config: ReceiverConfig | None = None,
                 camera_ids=(0, 1)) -> None:
        self.path, self.edge_clock = path, edge_clock
        self.host_clock = FakeClock(0)
        self.replies: list[tuple[int, bytes]] = []
        outer = self

        class HostLink:
            url = "sim"

            def send_to(self, data: bytes, source: str) -> bool:
                outer._reply = data
                return True

            def close(self) -> None:
                pass

        self.receiver = Receiver(HostLink(), camera_ids, receiver_config or ReceiverConfig(), self.host_clock)
        self.drop = False

    def send(self, data: bytes) -> bool:
        t0 = self.edge_clock.now_ns()
        ex = self.path.exchange(t0)
        if self.drop:
            return True
        self.host_clock.sleep_until(ex.t1_ns)
        self._reply = None
        self.receiver.handle(data, ex.t1_ns, "edge:1")
        reply = wire.decode_message(self._reply)
        # The reply leaves at the receiver's t2; re-stamp it with the simulated one.
        reply = wire.SyncReply(**{**reply.__dict__, "t2_ns": ex.t2_ns})
        self.replies.append((ex.t3_ns, wire.encode_message(reply)))
        return True

    def recv(self, timeout_s: float):
        return None


def step(client: SyncClient, link: Wire, clock: FakeClock, n: int, interval_ns: int = 50_000_000) -> None:
    for _ in range(n):
        client._send()
        for t3, data in link.replies:
            client.handle(data, t3)
        link.replies.clear()
        clock.advance(interval_ns)


def test_the_client_and_the_hosts_answers_give_the_host_the_edge_clock():
    clock = FakeClock(10**12)
    path = SimPath(4 * HOURS + 987_654_321, 60e-6, seed=7)
    link = Wire(path, clock)
    client = SyncClient(link, camera_id=1, clock=clock, epoch=0x1234)
    step(client, link, clock, 40)                                   # 2 s
    model = client.model()
    now = clock.now_ns()
    assert abs(model.to_host(now) - path.host_of(now)) <= 200_000
    # The host converts with the model the last request carried (one exchange behind).
    host_model = link.receiver.assembler.clock(1)
    assert host_model.synced and abs(host_model.to_host(now) - path.host_of(now)) <= 200_000
    assert link.receiver.stats().camera(1).sync_requests == 40
    # Timeline: host instants onto the edge clock.
    h = path.host_of(now) + 5_000_000_000
    assert abs(client.to_local(h) - (now + 5_000_000_000)) <= 250_000


def test_a_new_host_clock_restarts_the_estimate(caplog):
    clock = FakeClock(10**12)
    link = Wire(SimPath(HOURS, 0.0, seed=1), clock)
    client = SyncClient(link, camera_id=0, clock=clock)
    step(client, link, clock, 20)
    assert abs(client.model().offset_ns - HOURS) < 200_000
    link.path = SimPath(-HOURS, 0.0, seed=2)                       # the host moved to another PC
    link.receiver.host_clock_id ^= 0xFF
    with caplog.at_level(logging.WARNING):
        step(client, link, clock, 20)
    assert "host's clock changed" in caplog.text
    assert abs(client.model().offset_ns + HOURS) < 200_000


def test_replies_that_do_not_match_a_request_are_ignored():
    clock = FakeClock(10**12)
    link = Wire(SimPath(0, 0.0), clock)
    client = SyncClient(link, camera_id=0, clock=clock, epoch=5)
    step(client, link, clock, 3)
    good = client.stats().replies
    forged = wire.SyncReply(0, 5, 999, 1, 0, 1, 2)                  # an exchange never asked
    client.handle(wire.encode_message(forged), clock.now_ns())
    client.handle(b"garbage", clock.now_ns())
    stats = client.stats()
    assert stats.replies == good and stats.stale == 1


def test_the_host_starts_a_replay_timeline_when_every_camera_has_asked():
    clock = FakeClock(10**12)
    link = Wire(SimPath(HOURS, 0.0, seed=3), clock, camera_ids=(0, 1))
    a = SyncClient(link, camera_id=0, clock=clock, epoch=1)
    b = SyncClient(link, camera_id=1, clock=clock, epoch=2)
    step(a, link, clock, 5)
    step(b, link, clock, 5)
    got: dict[str, object] = {}
    ta = threading.Thread(target=lambda: got.setdefault("a", a.anchor("monotonic:take", 5_000_000_000)))
    ta.start()
    while a._timeline_request is None:         # the request is registered before the wait
        threading.Event().wait(0.001)
    step(a, link, clock, 3)
    assert link.receiver.assembler.timelines._domains[domain_id("monotonic:take")]["anchor"] is None   # pending
    with a._lock:
        assert "a" not in got
    tb = threading.Thread(target=lambda: got.setdefault("b", b.anchor("monotonic:take", 5_300_000_000)))
    tb.start()
    while b._timeline_request is None:
        threading.Event().wait(0.001)
    step(b, link, clock, 1)                    # the second camera asks: the timeline starts
    step(a, link, clock, 1)
    ta.join(5.0)
    tb.join(5.0)
    assert got["a"] == got["b"]
    anchor = got["a"]
    assert anchor.rec_ns == 5_000_000_000      # the earlier of the two takes' first frames
    host_now = link.host_clock.now_ns()
    assert 0 < anchor.host_ns - host_now <= ReceiverConfig().timeline_lead_s * 1e9 + 200_000_000


def test_without_a_host_a_timeline_request_gives_up_and_plays_locally(caplog):
    with open_receiver("udp://127.0.0.1:0") as mute, open_sender(f"udp://127.0.0.1:{mute.address[1]}") as tx:
        client = SyncClient(tx, camera_id=0, config=SyncConfig(no_host_s=0.3)).start()
        try:
            with caplog.at_level(logging.WARNING):
                anchor = client.anchor("index", 0)
        finally:
            client.close()
    assert anchor is not None and anchor.rec_ns == 0
    assert "does not answer" in caplog.text
    assert not client.model().synced


# -- over UDP on loopback: the real thread, the real host ------------------------------------------


def test_on_loopback_the_estimate_is_within_a_fifth_of_a_millisecond_within_two_seconds():
    with Receiver.open("udp://127.0.0.1:0", (0,)) as receiver:
        receiver.start()
        with open_sender(f"udp://127.0.0.1:{receiver.address[1]}") as tx, SyncClient(tx, camera_id=0) as client:
            assert client.wait_synced(timeout_s=30.0)
            # 2 s of exchanges after the first reply (exchange count, not wall time: on a busy
            # machine the thread may run late, the figure is what 2 s of the schedule gives).
            while client.stats().replies < 40:
                client._lock.acquire()
                client._lock.wait(0.05)
                client._lock.release()
            model = client.model()
        host_view = receiver.stats().camera(0)
    # One machine: the true offset is 0.
    assert abs(model.offset_ns) <= max(200_000, model.uncertainty_ns)
    assert abs(model.offset_ns) <= 200_000 or model.rtt_ns > 400_000   # only a machine too busy to answer fast misses
    assert host_view.clock.synced and host_view.sync_requests >= 40
