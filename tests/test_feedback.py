# SPDX-License-Identifier: MIT
"""The host's corrections to its edges (host.feedback): what is sent when, and that an edge takes
them (the agent renames its tracker's blobs and updates its view of the subject)."""

from __future__ import annotations

from types import MappingProxyType

import numpy as np
import pytest

from hal import wire
from hal.calibration import arc_rig
from hal.clock import FakeClock
from hal.clocksync import SyncClient
from host.feedback import EdgeFeedback, FeedbackConfig
from host.identity import Relabel

P = 33_333_333


class FakePose:
    def __init__(self, k: int, crossed: np.ndarray, heading_known: bool = False, heading_rad: float = 0.0):
        self.t_capture_ns = k * P
        self.relabel = Relabel(crossed, np.zeros_like(crossed, dtype=np.int8), np.full(2, np.inf))
        self.packets = MappingProxyType({c: wire.BlobPacket(c, k, k, k * P + c, 0, 0, 640, 480, ()) for c in range(4)})
        self.heading_known = heading_known
        self.heading_rad = heading_rad
        self.blobs_m = np.zeros((6, 3)) + [0.0, 0.0, 1.0]


def test_a_camera_crossed_three_poses_in_a_row_is_told_once_then_not_during_the_cooldown():
    sent = []
    fb = EdgeFeedback(arc_rig(4), lambda c, data: sent.append((c, wire.decode_message(data))) or True,
                      lambda c: 100 + c, FeedbackConfig(streak=3, cooldown_s=0.5))
    crossed = np.zeros((4, 2), dtype=bool)
    crossed[2, 0] = True                                   # camera 2's hands crossed
    for k in range(3):
        fb(FakePose(k, crossed if k else np.zeros((4, 2), dtype=bool)))
    assert sent == []                                      # two in a row so far
    fb(FakePose(3, crossed))
    ((cam, c),) = sent
    assert cam == 2 and c.swap_hands and not c.swap_feet and c.epoch == 102 and c.t_capture_ns == 3 * P + 2
    for k in range(4, 16):                                 # still crossed (the edge has not taken it yet)
        fb(FakePose(k, crossed))
    assert len(sent) == 1                                  # within the 0.5 s cooldown
    for k in range(16, 22):
        fb(FakePose(k, crossed))
    assert len(sent) == 2 and sent[1][1].sequence > sent[0][1].sequence


def test_views_follow_the_heading_and_edges_without_clock_sync_are_not_told():
    sent = []
    fb = EdgeFeedback(arc_rig(4), lambda c, data: sent.append((c, wire.decode_message(data))) or True,
                      lambda c: None if c == 3 else 7, FeedbackConfig(view_interval_s=0.5))
    none = np.zeros((4, 2), dtype=bool)
    fb(FakePose(0, none))                                  # heading not known yet: no views
    assert sent == []
    fb(FakePose(1, none, heading_known=True, heading_rad=np.pi))   # the subject turned round
    views = {c: m.view_deg for c, m in sent}
    assert set(views) == {0, 1, 2}                         # camera 3's edge does not sync
    from hal.calibration import view_deg

    rig = arc_rig(4)
    for c, v in views.items():
        expect = view_deg(rig[c]) + (180.0 if view_deg(rig[c]) < 0 else -180.0)
        assert abs(v - expect) < 1e-3
    fb(FakePose(2, none, heading_known=True, heading_rad=np.pi))
    assert len(sent) == 3                                  # not again within 0.5 s


def test_views_wait_while_the_heading_swings_and_follow_once_it_settles():
    """A heading turning 90° in 0.5 s (a roundhouse kick) is behind the body: no view is sent
    while it has turned more than view_settle_rad (20°) over the last 0.5 s; once it has turned
    less than that, views go out again, every 0.5 s. A slow turn (10° in 0.5 s) gets them all."""
    sent = []
    fb = EdgeFeedback(arc_rig(4), lambda c, data: sent.append((c, wire.decode_message(data))) or True,
                      lambda c: 7, FeedbackConfig(view_interval_s=0.5))
    none = np.zeros((4, 2), dtype=bool)
    fb(FakePose(0, none, heading_known=True, heading_rad=0.0))
    assert len(sent) == 4                                  # the first known heading: one view each
    for k in range(1, 16):                                 # 90° over the next 0.5 s (pose 15: 90°)
        fb(FakePose(k, none, heading_known=True, heading_rad=np.radians(6.0 * k)))
    assert len(sent) == 4
    for k in range(16, 27):                                # held at 90°: 0.5 s ago it was < 70°
        fb(FakePose(k, none, heading_known=True, heading_rad=np.radians(90.0)))
    assert len(sent) == 4
    fb(FakePose(27, none, heading_known=True, heading_rad=np.radians(90.0)))
    assert len(sent) == 8                                  # 0.5 s ago 72°: settled, where it faces now
    assert {round(m.view_deg) for _, m in sent[4:]} != {round(m.view_deg) for _, m in sent[:4]}
    slow = []
    fb = EdgeFeedback(arc_rig(4), lambda c, data: slow.append(c) or True, lambda c: 7, FeedbackConfig(view_interval_s=0.5))
    for k in range(61):                                    # 10° per 0.5 s for 2 s
        fb(FakePose(k, none, heading_known=True, heading_rad=np.radians(10.0 * k / 15.0)))
    assert len(slow) == 4 * 4                              # poses 0, 16, 32, 48: every view interval
    with pytest.raises(ValueError, match="view_settle_rad"):
        FeedbackConfig(view_settle_rad=0.0)


def test_the_edge_takes_its_own_process_corrections_renames_kept_until_taken_the_newest_view():
    class Link:
        def send(self, data):
            return True

        def recv(self, timeout_s):
            return None

    client = SyncClient(Link(), camera_id=1, clock=FakeClock(0), epoch=55)
    client.handle(wire.encode_message(wire.Correction(1, 99, 1, swap_hands=True)), 0)    # another process's
    client.handle(wire.encode_message(wire.Correction(2, 55, 1, swap_hands=True)), 0)    # another camera's
    assert client.take_correction() is None
    client.handle(wire.encode_message(wire.Correction(1, 55, 1, swap_feet=True, t_capture_ns=5)), 0)
    client.handle(wire.encode_message(wire.Correction(1, 55, 1, swap_feet=True, t_capture_ns=5)), 0)  # a duplicate
    client.handle(wire.encode_message(wire.Correction(1, 55, 2, view_deg=-30.0)), 0)
    client.handle(wire.encode_message(wire.Correction(1, 55, 3, view_deg=-35.0)), 0)
    # Between two frames: the rename is kept (a view in the same interval once dropped it) and
    # the newest view wins.
    c = client.take_correction()
    assert (c.sequence, c.swap_feet, c.swap_hands, c.view_deg, c.t_capture_ns) == (3, True, False, -35.0, 5)
    assert client.take_correction() is None
    client.handle(wire.encode_message(wire.Correction(1, 55, 4, view_deg=10.0)), 0)
    c = client.take_correction()
    assert (c.swap_feet, c.view_deg) == (False, 10.0)                     # taken renames are not repeated
    assert client.corrections == 4                                      # the duplicate not counted


def test_swap_names_and_with_view_change_only_what_they_say():
    from edge.blobs import BlobTrack, TrackState, swap_names

    tracks = tuple(BlobTrack(x=float(i)) for i in range(6))
    s = swap_names(TrackState(tracks, 9), hands=True)
    assert [b.x for b in s.blobs] == [0, 2, 1, 3, 4, 5] and s.frames == 9
    s = swap_names(s, feet=True)
    assert [b.x for b in s.blobs] == [0, 2, 1, 4, 3, 5]


# -- offline: the host applies the renames itself ---------------------------------------------


def test_renamed_exchanges_the_pair_s_names_and_keeps_the_rest():
    from host.feedback import renamed

    blobs = tuple(wire.Blob(b, wire.Status.TRACKED, 10.0 * b, 5.0 * b, 100 + b, 100 + b) for b in range(6))
    packet = wire.BlobPacket(1, 7, 7, 1000, 0, 0, 640, 480, blobs)
    out = renamed(packet, hands=False, feet=True)
    assert [(b.id, b.x_px) for b in out.blobs] == [(0, 0.0), (1, 10.0), (2, 20.0), (3, 40.0), (4, 30.0), (5, 50.0)]
    assert renamed(packet, hands=False, feet=False) is packet
    assert wire.decode(wire.encode(out)) == out                       # still a valid packet


def test_offline_renames_apply_from_the_pose_after_the_host_would_have_told_the_edge():
    from host.feedback import Renames
    from host.receiver import Group

    renames = Renames(arc_rig(4))
    crossed = np.zeros((4, 2), dtype=bool)
    crossed[1, 1] = True                                   # camera 1's feet crossed
    blobs = tuple(wire.Blob(b, wire.Status.TRACKED, 10.0 * b, 0.0, 100, 100) for b in range(6))

    def group(k):
        packets = {c: wire.BlobPacket(c, k, k, k * P, 0, 0, 640, 480, blobs) for c in range(4)}
        return Group(index=k, t_ref_ns=k * P, packets=packets, t_received_ns={c: k * P for c in range(4)},
                     t_capture_ns={c: k * P for c in range(4)}, expected=(0, 1, 2, 3), complete=True,
                     reason="complete", t_first_received_ns=k * P, t_emitted_ns=k * P)

    feet_x = []
    for k in range(6):
        g = renames.apply(group(k))
        feet_x.append([b.x_px for b in g.packets[1].blobs][3])
        renames.feedback(FakePose(k, crossed if k < 3 else np.zeros((4, 2), dtype=bool)))
    assert feet_x == [30.0, 30.0, 30.0, 40.0, 40.0, 40.0]   # told after the third crossed pose
    assert [b.x_px for b in renames.apply(group(9)).packets[0].blobs][3] == 30.0   # the others untouched


@pytest.mark.slow
def test_in_closed_loop_the_roundhouse_kick_keeps_its_left_hand():
    """The live roundhouse kick on the arc, edges and host in lockstep with the corrections going
    back (`pipeline_scenes.closed_loop`), the feedback starting on the frame that put the view
    interval where the failing live runs had it. Camera 2's hands cross while they touch (frame
    ~60); before the identity search was asked about two thrown-out rays that meet, its crossed
    view and camera 3 made a ghost left hand that drifted 0.6 m (34 frames over 200 mm, p95 643
    mm) until frame 98. Now the host renames camera 2's hands by frame 70 and no hand or foot is
    200 mm off."""
    from helpers import need_shared
    from pipeline_scenes import closed_loop

    motion = need_shared("cmu-karate-bvh/mawashigeri.bvh")
    run = closed_loop(str(motion), 110, feedback_from=7)
    points = np.array([p.blobs_m for p in run.poses])
    err_mm = np.linalg.norm(points - run.truth_blobs_m, axis=2) * 1000.0
    print(f"\nleft hand median {np.median(err_mm[:, 1]):.1f} p95 {np.percentile(err_mm[:, 1], 95):.0f} "
          f"max {err_mm[:, 1].max():.0f} mm; renames {run.renames}; views applied {len(run.views)}")
    assert any(c == 2 and hands and k <= 70 for k, c, hands, _ in run.renames)
    assert (err_mm[:, 1:5] < 200.0).all(), np.argwhere(err_mm[:, 1:5] >= 200.0)[:5]
    assert np.median(err_mm[:, 1]) < 15.0
    assert len(run.views) >= 4 * 3                        # the views did reach every edge


@pytest.mark.slow
def test_a_rig_whose_side_cameras_start_first_is_not_born_with_its_hands_crossed():
    """Edges that join late, as on a loaded PC: the arc's outer camera 0 starts alone at a
    moment its start-up naming gets wrong (its side view, 60°, sees the twisting arms' sides
    swap), camera 1 and 2 later. The first poses' labels were a tie between crossing camera 0
    and crossing camera 1, continuity kept whichever won, and the renames then crossed every
    edge to match: a live `exercise` kept its hands crossed for the whole take (777 mm median,
    in 2 of 10 random staggered starts in closed loop). The body's facing now breaks the tie
    (`host.identity.resolve`)."""
    from pipeline_scenes import closed_loop

    run = closed_loop("exercise", 150, starts=(11, 27, 11, 40))
    points = np.array([p.blobs_m if p is not None else np.full((6, 3), np.nan) for p in run.poses])
    err_mm = np.linalg.norm(points - run.truth_blobs_m, axis=2) * 1000.0
    print(f"\nhands median {np.nanmedian(err_mm[40:, 1]):.1f} / {np.nanmedian(err_mm[40:, 2]):.1f} mm; renames {run.renames}")
    assert (err_mm[40:, 1:3] < 100.0).all(), np.argwhere(err_mm[40:, 1:3] >= 100.0)[:5]
    assert (np.nanmedian(err_mm[40:, 1:5], axis=0) < 15.0).all()
    assert any(c == 0 and hands for _, c, hands, _ in run.renames)    # the crossed camera was told

