# SPDX-License-Identifier: MIT
"""A swivel model learned from real motion capture: where the elbow (knee) sits on its circle,
from where the hand (foot) is.

Six blobs fix a limb's root and end but not the middle joint: it may be anywhere on a circle
about the root → end axis (the paper's swivel). A constant swivel (`host.ik.DEFAULT_SWIVELS_DEG`)
puts the elbow where it is on average; real arms move it with the hand: down and out with the
hand in front at shoulder height, back with the hand by the hip, up with the hand overhead.

The model: per limb type (arms, legs) the swivel φ (the IK's own definition: `host.ik`'s zero
and outward-positive sense) as a function of the end's direction d from the root in the torso
frame (x subject's right, y forward, z up) and the reach ρ = |end − root| / (L1 + L2):

    (cos φ, sin φ) ∝ Σ_k c_k · m_k(dx, dy, dz, ρ)        φ = atan2(sin, cos)

with m_k the monomials of total degree ≤ `DEGREE` (35 terms for 3), fitted by least squares on
unit (cos φ, sin φ) of every frame where the swivel is defined (the middle joint at least 10 mm
off the axis), regularised towards the constant swivel (ridge on the difference from it): where
the data do not say, the model says what the constant does. Left limbs are mirrored onto right ones (x → −x: the same φ,
which is outward-positive on both sides), so one table serves both and the model is symmetric.

Data (`host.bench.swivel`'s loaders, real mocap in ../shared/data): the CMU clips 14_14 and 131_01 and
the karate front kick, roundhouse kick and punch (cmu-bvh, cmu-karate-bvh), every limb; the
Vicon arm (upper-limb-c3d, real skin markers) is used only to test. `python -m host.swivel_model`
rebuilds the shipped table (`host/models/swivel.toml`, a few kB) from all five clips and prints
the leave-one-clip-out evaluation: for each clip, the model fitted on the other four against
that clip's elbows and knees, beside the constant swivel and the per-frame searched one.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import sys
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from hal import tomlw
from hal.config import from_table
from hal.errors import ConfigError

__all__ = ["DEGREE", "SwivelModel", "monomials", "shipped", "load", "fit", "main"]

DEGREE = 3
MODEL_FORMAT = 1
RIDGE = 1e-2
DEFINED_M = 0.010         # the swivel is defined when the middle joint is this far off the axis
_EXPONENTS = tuple(e for e in itertools.product(range(DEGREE + 1), repeat=4) if sum(e) <= DEGREE)


_EXP = np.array(_EXPONENTS, dtype=np.intp)            # K×4
_FLAT = _EXP + np.arange(4) * (DEGREE + 1)             # K×4 indices into a flattened 4×(DEGREE+1) power table
assert DEGREE == 3   # SwivelModel.predict's a⊗a⊗a is degree 3
_MIRROR = np.array([[-1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 1.0, 1.0], [1.0, 1.0, 1.0]])   # left limbs onto right


def monomials(d: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """…×K features: the monomials of (dx, dy, dz, ρ) of total degree ≤ DEGREE (d: …×3 unit).

    A table of every variable's powers, then one product of four gathers: a handful of numpy
    calls whatever the degree (this runs on every pose, for 4 limbs)."""
    v = np.concatenate([np.asarray(d, dtype=np.float64), np.asarray(reach, dtype=np.float64)[..., None]], axis=-1)
    powers = [np.ones_like(v), v]
    for _ in range(DEGREE - 1):
        powers.append(powers[-1] * v)                 # products, not pow(): several times faster
    pw = np.stack(powers, axis=-1)                    # …×4×(DEGREE+1)
    flat = pw.reshape(pw.shape[:-2] + (-1,))
    return flat[..., _FLAT].prod(axis=-1)


@dataclass(frozen=True, eq=False)
class SwivelModel:
    """Coefficients K×2 (cos, sin) for arms and for legs, right-side convention (module
    docstring); trained_on: the clips it was fitted to."""

    arms: np.ndarray
    legs: np.ndarray
    trained_on: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        shape = (len(_EXPONENTS), 2)
        if any(np.shape(c) != shape or not np.isfinite(c).all() for c in (self.arms, self.legs)):
            raise ValueError(f"coefficients must be {shape[0]}×2 finite numbers per limb type")

    def predict(self, directions: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """4 swivels φ (radians, LIMB_NAMES order) from 4×3 unit torso-frame directions and 4 reaches.

        Every monomial of degree ≤ 3 in v = (dx, dy, dz, ρ) is a product a_i·a_j·a_k of
        a = (1, v): so the outer product a⊗a⊗a (125 numbers, each monomial at least once) times a
        125×2 table holding each coefficient once (`_outer`) is the model, in five numpy calls
        (this runs on every pose; the `monomials` route took three times as long)."""
        a = np.empty((4, 5))
        a[:, 0] = 1.0
        a[:, 1:4] = np.asarray(directions, dtype=np.float64) * _MIRROR
        a[:, 4] = reach
        aa = (a[:, :, None] * a[:, None, :]).reshape(4, 25, 1) * a[:, None, :]       # 4×25×5
        cs = np.matmul(aa.reshape(4, 1, 125), self._outer)[:, 0]                    # 4×2
        return np.arctan2(cs[:, 1], cs[:, 0])

    @functools.cached_property
    def _outer(self) -> np.ndarray:
        """4×125×2: each limb's coefficients on a⊗a⊗a (`predict`), each monomial's coefficient
        at one of the index triples that make it, zeros at the others."""
        table = np.zeros((2, 5, 5, 5, 2))
        for n, e in enumerate(_EXPONENTS):
            factors = [1 + var for var, p in enumerate(e) for _ in range(p)]     # a indices, 1..4
            i, j, k = (factors + [0, 0, 0])[:3]
            table[0, i, j, k] = self.arms[n]
            table[1, i, j, k] = self.legs[n]
        table = table.reshape(2, 125, 2)
        return np.stack([table[0], table[0], table[1], table[1]])

    def to_dict(self) -> dict:
        return {"model_format": MODEL_FORMAT, "degree": DEGREE, "trained_on": list(self.trained_on),
                "arms": [[float(c) for c in row] for row in self.arms],
                "legs": [[float(c) for c in row] for row in self.legs]}

    def dump(self, path: str | Path) -> None:
        header = ("# The learned swivel model (host/swivel_model.py): coefficients of (cos φ, sin φ) over the\n"
                  "# monomials of (dx, dy, dz, reach); rebuild with: python -m host.swivel_model --out FILE\n")
        Path(path).write_text(header + tomlw.dumps(self.to_dict()), encoding="utf-8")


def _from_dict(data: dict, source: str) -> SwivelModel:
    if data.get("model_format") != MODEL_FORMAT or data.get("degree") != DEGREE:
        raise ConfigError(f"swivel model {source}: format {data.get('model_format')!r} degree {data.get('degree')!r}, "
                          f"this blobcap reads format {MODEL_FORMAT} degree {DEGREE}; rebuild it: python -m "
                          f"host.swivel_model --out {source}")
    table = {k: v for k, v in data.items() if k not in ("model_format", "degree")}
    return from_table(SwivelModel, table, f"swivel model {source}")


def load(path: str | Path) -> SwivelModel:
    """A model file (one-line ConfigError naming it when missing or malformed)."""
    return _from_dict(tomlw.load_file(path, "swivel model", "rebuild it: python -m host.swivel_model --out FILE"),
                      str(path))


@functools.lru_cache(maxsize=1)
def shipped() -> SwivelModel:
    """The table shipped with blobcap (package data: works from an installed wheel)."""
    text = resources.files("host").joinpath("models/swivel.toml").read_text(encoding="utf-8")
    return _from_dict(tomllib.loads(text), "host/models/swivel.toml")


# -- training -------------------------------------------------------------------------------------


def _samples(track, config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N×3 mirrored root-frame directions, N reaches, N swivels) of one limb's defined frames."""
    from host.ik import measure_swivels

    S, E, W, R = track.root_m, track.mid_m, track.end_m, track.torso_frames
    d, reach = _directions_and_reach(track)
    phi = measure_swivels(S, E, W, config, frames=R, limb=track.limb_index)
    p = np.einsum("fji,fj->fi", R, E - S)
    defined = np.linalg.norm(p - np.sum(p * d, axis=1, keepdims=True) * d, axis=1) >= DEFINED_M
    return _mirrored(track, d)[defined], reach[defined], phi[defined]


def _directions_and_reach(track) -> tuple[np.ndarray, np.ndarray]:
    """(N×3 unit root → end directions in the torso frame, N reaches as shares of the limb's own
    length: the medians of its two links over the track) of one limb."""
    S, E, W, R = track.root_m, track.mid_m, track.end_m, track.torso_frames
    l1 = float(np.median(np.linalg.norm(E - S, axis=1)))
    l2 = float(np.median(np.linalg.norm(W - E, axis=1)))
    v = W - S
    dist = np.linalg.norm(v, axis=1)
    return np.einsum("fji,fj->fi", R, v) / np.maximum(dist, 1e-12)[:, None], dist / (l1 + l2)


def _mirrored(track, d: np.ndarray) -> np.ndarray:
    """Directions of a left limb mirrored onto the right one (the model's convention)."""
    return d * np.array([-1.0, 1.0, 1.0]) if track.limb.startswith("left") else d


def _fit(d: np.ndarray, reach: np.ndarray, phi: np.ndarray, prior_rad: float) -> np.ndarray:
    """Coefficients K×2: the constant `prior_rad` plus ridge-regularised corrections."""
    m = monomials(d, reach)
    y0 = np.array([math.cos(prior_rad), math.sin(prior_rad)])
    y = np.stack([np.cos(phi), np.sin(phi)], axis=1) - y0
    a = m.T @ m + RIDGE * len(m) * np.eye(m.shape[1])
    c = np.linalg.solve(a, m.T @ y)
    c[_EXPONENTS.index((0, 0, 0, 0))] += y0        # the constant monomial carries the prior
    return c


def fit(tracks: Sequence, config=None) -> SwivelModel:
    """The model fitted to `tracks` (`host.bench.swivel.LimbTrack`s, arms and legs)."""
    from host.ik import IKConfig

    config = config or IKConfig()
    parts: dict[str, list] = {"arm": [], "leg": []}
    for t in tracks:
        parts["arm" if t.limb.endswith("arm") else "leg"].append(_samples(t, config))
    coef = {}
    for kind, samples in parts.items():
        if not samples:
            raise ConfigError(f"swivel model: no {kind} frames to learn from")
        prior = float(config.swivels[1 if kind == "arm" else 3])     # the right limb's constant (symmetric)
        coef[kind] = _fit(*(np.concatenate(s) for s in zip(*samples)), prior)
    return SwivelModel(coef["arm"], coef["leg"], tuple(sorted({t.clip for t in tracks})))


def training_tracks(data_dir: Path) -> list:
    """Every limb of the five real clips (host.bench.swivel's loaders)."""
    from host.bench.swivel import ARMS, CMU_UNIT_M, INCH_M, LEGS, load_bvh_limbs

    clips = (("cmu-bvh/14_14.bvh", "CMU 14_14", "cgspeed", CMU_UNIT_M), ("cmu-bvh/131_01.bvh", "CMU 131_01", "cgspeed", CMU_UNIT_M),
             ("cmu-karate-bvh/frontkick001.bvh", "karate front kick", "asf", INCH_M),
             ("cmu-karate-bvh/mawashigeri.bvh", "karate mawashi-geri", "asf", INCH_M),
             ("cmu-karate-bvh/oiduki001.bvh", "karate oi-zuki", "asf", INCH_M))
    tracks, missing = [], []
    for rel, label, scheme, unit in clips:
        path = Path(data_dir) / rel
        if not path.is_file():
            missing.append(rel)
            continue
        tracks += load_bvh_limbs(path, label, scheme, unit, ARMS + LEGS)
    if missing:
        raise ConfigError(f"swivel model: {', '.join(missing)} not found under {data_dir} (the real mocap it learns from)")
    return tracks


def _errors_mm(track, swivels: np.ndarray) -> np.ndarray:
    from host.ik import IKConfig, solve_limbs, swivel_zero

    config = IKConfig()
    S, E, W, R = track.root_m, track.mid_m, track.end_m, track.torso_frames
    l1 = float(np.median(np.linalg.norm(E - S, axis=1)))
    l2 = float(np.median(np.linalg.norm(W - E, axis=1)))
    dist = np.linalg.norm(W - S, axis=1)
    d = np.einsum("fji,fj->fi", R, W - S) / np.maximum(dist, 1e-12)[:, None]
    u, _ = swivel_zero(d, config, track.limb_index)
    sol = solve_limbs(S, W, l1, l2, np.broadcast_to(swivels, dist.shape), u, senses=config.senses[track.limb_index],
                      frames=R)
    return np.linalg.norm(sol.mids_m - E, axis=1) * 1e3


def predict_track(model: SwivelModel, track) -> np.ndarray:
    """The model's swivel for every frame of one limb (its own lengths for the reach)."""
    d, reach = _directions_and_reach(track)
    m = monomials(_mirrored(track, d), reach)
    cs = m @ (model.arms if track.limb.endswith("arm") else model.legs)
    return np.arctan2(cs[:, 1], cs[:, 0])


def evaluate(tracks: Sequence, extra_test: Sequence = ()) -> list[dict]:
    """Leave one clip out: per clip and limb type, elbow (knee) error median / p95 mm of the model
    fitted on the other clips, the constant swivel and the searched one; `extra_test` tracks
    (the Vicon arm) scored with the model fitted on every clip."""
    from host.ik import IKConfig, measure_swivels

    config = IKConfig()
    rows = []
    clips = sorted({t.clip for t in tracks})
    everything = fit(tracks)
    for clip, held in [(c, [t for t in tracks if t.clip == c]) for c in clips] + [("(test only)", list(extra_test))]:
        if not held:
            continue
        model = everything if clip == "(test only)" else fit([t for t in tracks if t.clip != clip])
        for kind in ("arm", "leg"):
            limbs = [t for t in held if t.limb.endswith(kind)]
            if not limbs:
                continue
            e = {"model": [], "constant": [], "searched": []}
            for t in limbs:
                e["model"].append(_errors_mm(t, predict_track(model, t)))
                e["constant"].append(_errors_mm(t, float(config.swivels[t.limb_index])))
                e["searched"].append(_errors_mm(t, measure_swivels(t.root_m, t.mid_m, t.end_m, config,
                                                                   frames=t.torso_frames, limb=t.limb_index)))
            row = {"clip": limbs[0].clip, "limbs": kind + "s", "frames": int(sum(len(t.root_m) for t in limbs))}
            for k, v in e.items():
                a = np.concatenate(v)
                row[k] = {"median": float(np.median(a)), "p95": float(np.percentile(a, 95))}
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    from host.bench.swivel import VICON_CSV, default_data_dir, load_vicon_arm

    parser = argparse.ArgumentParser(prog="python -m host.swivel_model",
                                     description="Rebuild the swivel model from ../shared/data and print the "
                                                 "leave-one-clip-out evaluation.")
    parser.add_argument("--data", type=Path, default=None, help="the shared real-data folder")
    parser.add_argument("--out", type=Path, default=None, help="write the model here (default: only evaluate)")
    parser.add_argument("--json", action="store_true", help="print the evaluation as JSON")
    args = parser.parse_args(argv)
    data = args.data or default_data_dir()
    try:
        tracks = training_tracks(data)
        vicon = [load_vicon_arm(data / VICON_CSV[0])] if (data / VICON_CSV[0]).is_file() else []
    except ConfigError as exc:
        print(f"python -m host.swivel_model: error: {exc}", file=sys.stderr)
        return 1
    rows = evaluate(tracks, vicon)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'held-out clip':<22}{'limbs':<6}{'frames':>7}   model / constant / searched swivel (median/p95 mm)")
        for r in rows:
            print(f"{r['clip']:<22}{r['limbs']:<6}{r['frames']:>7}   " + "   ".join(
                f"{r[k]['median']:.0f}/{r[k]['p95']:.0f}" for k in ("model", "constant", "searched")))
    if args.out is not None:
        model = fit(tracks)
        model.dump(args.out)
        size = args.out.stat().st_size
        print(f"wrote {args.out} ({size} bytes), trained on {', '.join(model.trained_on)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
