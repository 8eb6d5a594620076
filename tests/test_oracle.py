# SPDX-License-Identifier: MIT
"""The oracle study: from perfect blobs, the performer's own proportions put the elbows and
knees where the model's cannot (the floor under issue 11's elbow and knee rows)."""

from __future__ import annotations

from host.bench import oracle


def test_true_proportions_beat_the_models_and_the_floor_is_reported():
    rows = oracle.study(clips=["walk", "idle"], step_s=0.5)
    assert set(rows) == {"walk", "idle"}
    for name, r in rows.items():
        for joint in ("left_elbow", "right_elbow"):
            model, true = r["model"][joint], r["true dims"][joint]
            # Measured on this simulator's performer: 78-85 mm with the model's shoulders, 6-15 with its own.
            assert true["median"] < 0.5 * model["median"] and true["median"] < 25, (name, joint, model, true)
            # What the host measures on the subject from the blobs alone comes between: 26-30 mm here.
            measured = r["measured"][joint]
            assert true["median"] < measured["median"] < 0.5 * model["median"], (name, joint, model, measured)
    assert "measured: elbows" in oracle.format_table(rows)
