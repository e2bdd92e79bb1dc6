"""Procedural shape families with structural weak spots, and closed meshes from disk, as unit-cube Solids.

Every family is a function `family(rng) -> (Manifold, params, landmarks)` built from manifold3d primitives with
proportions drawn from `rng`, so each call gives a different member with thin necks, legs, stems or handles where
fracture should happen. `make_shape` normalises the result into the unit-cube frame used everywhere in training
(bounding box centred at the origin, longest side 1, as in Breaking Bad) and carries the landmarks (named points
such as the neck of an hourglass, used by the weak-spot check) into that frame.

Sizes below are in build units (objects are roughly 1 unit tall). Thin parts are kept at least ~0.07 units thick
so the coarse tetrahedral mesh (voxel size ~0.03-0.04 after normalisation) still resolves them.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import manifold3d as m3d
import numpy as np
from scipy.interpolate import PchipInterpolator

from usdfrac.solid import NotAManifold, Solid, manifold_of

log = logging.getLogger(__name__)

SEGMENTS = 32  # circular segments: enough for the tet mesh's resolution, few triangles for the winding test


@dataclass(frozen=True)
class Shape:
    """A solid in the unit-cube frame with how it was made.

    family:    family name ("dumbbell", ..., or "mesh" for a file)
    params:    the drawn proportions (JSON-serialisable), for the dataset's provenance
    solid:     the closed triangle solid, bounding box centred at the origin, longest side 1
    landmarks: name -> (3,) float64 point in the same frame (e.g. "neck")
    """

    family: str
    params: dict
    solid: Solid
    landmarks: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- building blocks


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _revolve(heights: list[float], radii: list[float], *, samples: int = 40) -> m3d.Manifold:
    """Solid of revolution about z through a smooth monotone (PCHIP) profile r(z) of the given control points."""
    z = np.linspace(heights[0], heights[-1], samples)
    r = np.maximum(PchipInterpolator(heights, radii)(z), 1e-3)
    outline = [(0.0, heights[0])] + list(zip(r.tolist(), z.tolist())) + [(0.0, heights[-1])]
    return m3d.Manifold.revolve(m3d.CrossSection([outline]), SEGMENTS)


def _rotation_to(direction: np.ndarray) -> np.ndarray:
    """(3, 3) rotation taking +z onto `direction` (Rodrigues)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(z, d), float(z @ d)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def _rod(start, end, r0: float, r1: float | None = None) -> m3d.Manifold:
    """A cylinder (or cone when r1 is given) from `start` to `end`."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    axis = end - start
    rod = m3d.Manifold.cylinder(float(np.linalg.norm(axis)), r0, r0 if r1 is None else r1, SEGMENTS)
    affine = np.hstack([_rotation_to(axis), start[:, None]])
    return rod.transform(affine)


def _ball(centre, radius: float, scale=(1.0, 1.0, 1.0)) -> m3d.Manifold:
    return m3d.Manifold.sphere(radius, SEGMENTS).scale(tuple(scale)).translate(tuple(map(float, centre)))


def _box(lo, hi) -> m3d.Manifold:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return m3d.Manifold.cube(tuple(hi - lo)).translate(tuple(lo))


def _union(parts: list[m3d.Manifold]) -> m3d.Manifold:
    return m3d.Manifold.batch_boolean(parts, m3d.OpType.Add)


# ---------------------------------------------------------------------------------------------------- families


def hourglass(rng: np.random.Generator):
    """Two bulbs joined by a narrow waist; the 'vase' style has a small flared top instead of a second bulb."""
    style = "vase" if rng.random() < 0.4 else "hourglass"
    rb, rn = _u(rng, 0.28, 0.4), _u(rng, 0.07, 0.13)
    zn = _u(rng, 0.35, 0.65) if style == "hourglass" else _u(rng, 0.6, 0.75)
    rt = _u(rng, 0.25, 0.4) if style == "hourglass" else _u(rng, rn + 0.05, rn + 0.12)
    heights = [0.0, zn * 0.45, zn, zn + (1 - zn) * 0.55, 1.0]
    radii = [rb * 0.75, rb, rn, rt, rt * (0.75 if style == "hourglass" else 1.1)]
    params = dict(style=style, bottom_radius=rb, neck_radius=rn, neck_height=zn, top_radius=rt)
    return _revolve(heights, radii), params, {"neck": [0.0, 0.0, zn]}


def dumbbell(rng: np.random.Generator):
    """Two (possibly unequal, squashed) balls on a bar: the bar is the weak spot."""
    r1, r2 = _u(rng, 0.18, 0.3), _u(rng, 0.18, 0.3)
    length = _u(rng, 0.55, 0.95)
    rbar = _u(rng, 0.25, 0.45) * min(r1, r2)
    squash = _u(rng, 0.75, 1.0)
    parts = [_ball((0, 0, 0), r1, (1, 1, squash)), _ball((length, 0, 0), r2, (1, 1, squash)),
             _rod((0, 0, 0), (length, 0, 0), rbar)]
    params = dict(radius_a=r1, radius_b=r2, length=length, bar_radius=rbar, squash=squash)
    mid = (r1 + length - r2) / 2
    return _union(parts), params, {"neck": [mid, 0.0, 0.0]}


def _legs(rng, width, depth, height, thickness, inset, round_legs):
    legs = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (width / 2 - inset), sy * (depth / 2 - inset)
            if round_legs:
                legs.append(_rod((x, y, 0), (x, y, height + 1e-3), thickness / 2))
            else:
                legs.append(_box((x - thickness / 2, y - thickness / 2, 0), (x + thickness / 2, y + thickness / 2,
                                                                             height + 1e-3)))
    return legs


def table(rng: np.random.Generator):
    """A slab on four legs: the legs snap off."""
    w, d, h = _u(rng, 0.8, 1.2), _u(rng, 0.5, 0.9), _u(rng, 0.45, 0.8)
    top, leg, inset = _u(rng, 0.06, 0.11), _u(rng, 0.08, 0.13), _u(rng, 0.08, 0.15)
    round_legs = bool(rng.random() < 0.5)
    parts = [_box((-w / 2, -d / 2, h), (w / 2, d / 2, h + top))] + _legs(rng, w, d, h, leg, inset, round_legs)
    params = dict(width=w, depth=d, height=h, top=top, leg=leg, inset=inset, round_legs=round_legs)
    return _union(parts), params, {"leg_top": [w / 2 - inset, d / 2 - inset, h]}


def chair(rng: np.random.Generator):
    """A seat on four legs with a backrest on two posts: legs and posts are the weak spots."""
    w, d, h = _u(rng, 0.45, 0.6), _u(rng, 0.45, 0.6), _u(rng, 0.4, 0.55)
    seat, leg, inset = _u(rng, 0.07, 0.1), _u(rng, 0.07, 0.1), _u(rng, 0.05, 0.08)
    back_h, post = _u(rng, 0.35, 0.6), _u(rng, 0.07, 0.1)
    parts = [_box((-w / 2, -d / 2, h), (w / 2, d / 2, h + seat))] + _legs(rng, w, d, h, leg, inset, False)
    gap = _u(rng, 0.1, 0.25) * back_h
    y0 = d / 2 - post
    for sx in (-1, 1):
        x = sx * (w / 2 - inset)
        parts.append(_box((x - post / 2, y0, h + seat - 1e-3), (x + post / 2, d / 2, h + seat + gap + 1e-3)))
    parts.append(_box((-w / 2, y0, h + seat + gap), (w / 2, d / 2, h + seat + back_h)))
    params = dict(width=w, depth=d, height=h, seat=seat, leg=leg, inset=inset, back_height=back_h, post=post,
                  back_gap=gap)
    return _union(parts), params, {"leg_top": [w / 2 - inset, -(d / 2 - inset), h]}


def mug(rng: np.random.Generator):
    """A cylindrical body with a ring handle on its side: the handle breaks off."""
    r, h = _u(rng, 0.25, 0.38), _u(rng, 0.55, 0.95)
    major, minor = _u(rng, 0.14, 0.22) * h / 0.75, _u(rng, 0.04, 0.06)
    zc = _u(rng, 0.4, 0.6) * h
    body = _revolve([0.0, h], [r, r * _u(rng, 0.95, 1.1)], samples=4)
    ring = m3d.Manifold.revolve(m3d.CrossSection.circle(minor, SEGMENTS).translate((major, 0.0)), SEGMENTS)
    handle = ring.rotate((90.0, 0.0, 0.0)).translate((r, 0.0, zc))
    params = dict(radius=r, height=h, handle_major=major, handle_minor=minor, handle_height=zc)
    return _union([body, handle]), params, {"handle": [r + major, 0.0, zc]}


def wineglass(rng: np.random.Generator):
    """A foot, a thin stem and a solid bowl: the stem is the weak spot."""
    rf, tf = _u(rng, 0.22, 0.32), _u(rng, 0.05, 0.07)
    rs, ls = _u(rng, 0.045, 0.065), _u(rng, 0.25, 0.45)
    rb, hb = _u(rng, 0.22, 0.32), _u(rng, 0.3, 0.45)
    z1 = tf + ls
    heights = [0.0, tf, tf + 0.04, z1 * 0.6, z1, z1 + hb * 0.5, z1 + hb]
    radii = [rf, rf * 0.9, rs * 1.4, rs, rs * 1.4, rb, rb * _u(rng, 0.8, 1.0)]
    params = dict(foot_radius=rf, foot=tf, stem_radius=rs, stem_length=ls, bowl_radius=rb, bowl_height=hb)
    return _revolve(heights, radii, samples=60), params, {"neck": [0.0, 0.0, tf + ls * 0.6]}


def bottle(rng: np.random.Generator):
    """A wine bottle: wide body, shoulder, long narrow neck and a lip."""
    rb, hb = _u(rng, 0.2, 0.3), _u(rng, 0.5, 0.7)
    rn, ln = _u(rng, 0.06, 0.1), _u(rng, 0.2, 0.35)
    sh = _u(rng, 0.08, 0.18)
    heights = [0.0, hb, hb + sh, hb + sh + ln * 0.5, hb + sh + ln, hb + sh + ln + 0.05]
    radii = [rb, rb, rn * 1.3, rn, rn, rn * 1.3]
    params = dict(body_radius=rb, body_height=hb, shoulder=sh, neck_radius=rn, neck_length=ln)
    return _revolve(heights, radii), params, {"neck": [0.0, 0.0, hb + sh + ln * 0.5]}


def ring(rng: np.random.Generator):
    """A torus band, squashed into an ellipse, with a gem on top: the band breaks on both sides."""
    major, minor = _u(rng, 0.32, 0.42), _u(rng, 0.06, 0.1)
    squash = _u(rng, 0.7, 1.0)
    band = m3d.Manifold.revolve(m3d.CrossSection.circle(minor, SEGMENTS).translate((major, 0.0)), SEGMENTS)
    band = band.scale((1.0, squash, 1.0)).rotate((90.0, 0.0, 0.0))
    gem_r = _u(rng, 0.1, 0.16)
    gem = _ball((0, 0, major + gem_r * 0.6), gem_r) if rng.random() < 0.5 else \
        _box((-gem_r, -gem_r, major - minor), (gem_r, gem_r, major + gem_r * 1.4))
    params = dict(major=major, minor=minor, squash=squash, gem_radius=gem_r)
    return _union([band, gem]), params, {"band": [major, 0.0, 0.0]}


def creature(rng: np.random.Generator):
    """A quadruped: ellipsoid body, four legs, a neck with a head and a tail."""
    a, b, c = _u(rng, 0.3, 0.45), _u(rng, 0.14, 0.22), _u(rng, 0.14, 0.2)
    leg_r, leg_l = _u(rng, 0.045, 0.07), _u(rng, 0.25, 0.45)
    neck_r, neck_l = _u(rng, 0.045, 0.075), _u(rng, 0.2, 0.35)
    head_r = _u(rng, 0.09, 0.14)
    tilt = np.deg2rad(_u(rng, 30, 70))
    parts = [_ball((0, 0, 0), 1.0, (a, b, c))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            top = np.array([sx * a * 0.6, sy * b * 0.5, -c * 0.4])
            splay = np.array([sx * _u(rng, 0, 0.1), sy * _u(rng, 0, 0.1), -1.0])
            parts.append(_rod(top, top + leg_l * splay / np.linalg.norm(splay), leg_r))
    base = np.array([a * 0.75, 0, c * 0.3])
    tip = base + neck_l * np.array([np.cos(tilt), 0, np.sin(tilt)])
    parts += [_rod(base, tip, neck_r), _ball(tip, head_r)]
    tail_base = np.array([-a * 0.85, 0, c * 0.2])
    parts.append(_rod(tail_base, tail_base + _u(rng, 0.15, 0.3) * np.array([-0.8, 0, 0.6]), neck_r * 0.9,
                      neck_r * 0.6))
    params = dict(body=[a, b, c], leg_radius=leg_r, leg_length=leg_l, neck_radius=neck_r, neck_length=neck_l,
                  head_radius=head_r, neck_tilt=float(np.rad2deg(tilt)))
    return _union(parts), params, {"neck": ((base + tip) / 2).tolist()}


def tree(rng: np.random.Generator):
    """A trunk that forks twice into tapering branches with a knob at each tip."""
    trunk_r, trunk_l = _u(rng, 0.06, 0.09), _u(rng, 0.35, 0.55)
    parts: list[m3d.Manifold] = []
    tips = [(np.zeros(3), np.array([0.0, 0.0, 1.0]), trunk_l, trunk_r)]
    for depth in range(3):
        next_tips = []
        for start, direction, length, radius in tips:
            end = start + direction * length
            parts += [_rod(start - direction * radius * 0.5, end, radius, radius * 0.8), _ball(end, radius * 0.8)]
            if depth == 2:
                parts.append(_ball(end, _u(rng, 1.3, 2.0) * radius))
                continue
            for _ in range(int(rng.integers(2, 4))):
                polar, azimuth = np.deg2rad(_u(rng, 25, 55)), _u(rng, 0, 2 * np.pi)
                local = np.array([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)])
                child = _rotation_to(direction) @ local
                next_tips.append((end, child, length * _u(rng, 0.55, 0.8), max(radius * 0.8, 0.035)))
        tips = next_tips
    params = dict(trunk_radius=trunk_r, trunk_length=trunk_l)
    return _union(parts), params, {"fork": [0.0, 0.0, trunk_l]}


# ----------------------------------------------------------------------- families of issue 11 (not in dataset v1)


def _vessel(heights: list[float], radii: list[float], wall: float, *, samples: int = 40) -> m3d.Manifold:
    """An open-topped hollow solid of revolution: the outer profile r(z) (PCHIP through the control points, as in
    `_revolve`) with a cavity `wall` thick everywhere (the silhouette offset inwards), floor included, and open at
    the top (the cavity continues straight up through the rim)."""
    z = np.linspace(heights[0], heights[-1], samples)
    r = np.maximum(PchipInterpolator(heights, radii)(z), 1e-3)
    top, up = heights[-1], heights[-1] + 1.0
    right = list(zip(r.tolist(), z.tolist())) + [(float(r[-1]), up)]
    silhouette = m3d.CrossSection([[(-x, y) for x, y in reversed(right)] + right])  # mirrored: offset at the axis
    outer = silhouette - m3d.CrossSection.square((4.0, 1.0)).translate((-2.0, top))
    cavity = silhouette.offset(-wall, m3d.JoinType.Round, quality=SEGMENTS)
    # simplify: the offset's round joins can leave vertices ~1e-8 apart, which would make sliver triangles
    return m3d.Manifold.revolve((outer - cavity).simplify(1e-6), SEGMENTS)  # revolve keeps the x >= 0 half


def shelf(rng: np.random.Generator):
    """A bookcase: two side panels joined by 2-4 thin shelves, with a top or a back rail: the shelves snap at their
    joints with the sides."""
    w, d, h = _u(rng, 0.45, 0.8), _u(rng, 0.2, 0.32), _u(rng, 0.85, 1.1)
    # Boards along the voxel grid need > 1 voxel; shelves thinner and shallower than the sides, so that cutting a
    # shelf out at its two joints is cheaper than cutting through both sides.
    side, board = _u(rng, 0.1, 0.13), _u(rng, 0.085, 0.1)
    count = int(rng.integers(2, 5))
    extra = ["top", "rail", "none"][int(rng.integers(0, 3))]
    x_in = w / 2 - side
    parts = [_box((-w / 2, -d / 2, 0), (-x_in, d / 2, h)), _box((x_in, -d / 2, 0), (w / 2, d / 2, h))]
    plinth = _u(rng, 0.05, 0.12)
    flush = extra == "none"  # without a top or rail the last shelf closes the top of the sides
    span = (h - board - plinth) / (count - 1) if flush else (h - plinth) / count
    heights = [plinth + i * span + (0 if i == 0 or flush and i == count - 1 else _u(rng, -0.1, 0.1) * span)
               for i in range(count)]
    for z in heights:  # into the sides by half their thickness (one solid after union), set back from the front
        parts.append(_box((-x_in - side / 2, d / 2 - d * _u(rng, 0.65, 0.85), z), (x_in + side / 2, d / 2, z + board)))
    if extra == "top":
        parts.append(_box((-w / 2, -d / 2, h - 1e-3), (w / 2, d / 2, h + board)))
    elif extra == "rail":
        z = h - _u(rng, 0.05, 0.15)
        parts.append(_box((-x_in - side / 2, d / 2 - board, z - board), (x_in + side / 2, d / 2, z)))
    params = dict(width=w, depth=d, height=h, side=side, board=board, shelves=count, extra=extra,
                  shelf_heights=heights)
    return _union(parts), params, {"shelf_joint": [x_in, 0.0, heights[-1] + board / 2]}


def frame(rng: np.random.Generator):
    """A standing frame: a rectangular loop of bars (picture frame, window with mullions, or door frame) on a foot
    or base: a loop breaks at its thin bars."""
    style = ["picture", "window", "door"][int(rng.integers(0, 3))]
    w = _u(rng, 0.5, 0.8) if style != "door" else _u(rng, 0.45, 0.6)
    h = _u(rng, 0.7, 0.95) if style != "door" else _u(rng, 0.85, 1.0)
    bar, depth = _u(rng, 0.075, 0.1), _u(rng, 0.075, 0.12)
    base_h, base_d = _u(rng, 0.06, 0.1), _u(rng, 0.2, 0.35)
    if style == "door":  # a threshold slab the width of the frame
        parts = [_box((-w / 2 - 0.03, -base_d / 2, 0), (w / 2 + 0.03, base_d / 2, base_h))]
    else:  # a small foot under the middle of the bottom bar
        foot = _u(rng, 0.25, 0.5) * w
        parts = [_box((-foot / 2, -base_d / 2, 0), (foot / 2, base_d / 2, base_h))]
    z0, z1 = base_h - 1e-3, base_h + h
    parts += [_box((-w / 2, -depth / 2, z0), (-w / 2 + bar, depth / 2, z1)),  # the two uprights
              _box((w / 2 - bar, -depth / 2, z0), (w / 2, depth / 2, z1)),
              _box((-w / 2, -depth / 2, z1 - bar), (w / 2, depth / 2, z1))]  # the top bar
    if style != "door":
        parts.append(_box((-w / 2, -depth / 2, z0), (w / 2, depth / 2, z0 + bar)))  # the bottom bar
    mullions = 0
    if style == "window":
        thin = bar * _u(rng, 0.8, 1.0)
        parts.append(_box((-thin / 2, -depth / 2 * 0.8, z0 + bar / 2), (thin / 2, depth / 2 * 0.8, z1 - bar / 2)))
        mullions = 1
        if rng.random() < 0.5:
            zm = (z0 + z1) / 2
            parts.append(_box((-w / 2 + bar / 2, -depth / 2 * 0.8, zm - thin / 2),
                              (w / 2 - bar / 2, depth / 2 * 0.8, zm + thin / 2)))
            mullions = 2
    elif style == "door" and rng.random() < 0.5:
        zt = z1 - bar - _u(rng, 0.15, 0.25) * h  # a transom bar under the header
        parts.append(_box((-w / 2 + bar / 2, -depth / 2, zt - bar), (w / 2 - bar / 2, depth / 2, zt)))
        mullions = 1
    params = dict(style=style, width=w, height=h, bar=bar, depth=depth, base_height=base_h, base_depth=base_d,
                  mullions=mullions)
    return _union(parts), params, {"top_bar": [0.0, 0.0, z1 - bar / 2], "corner": [w / 2 - bar / 2, 0.0, z1 - bar / 2]}


def bowl(rng: np.random.Generator):
    """A hollow open bowl on a foot ring or on a stem and foot; with a stem, the stem is the weak spot."""
    style = "stem" if rng.random() < 0.4 else "ring"
    rim, bottom = _u(rng, 0.38, 0.5), _u(rng, 0.12, 0.2)
    hb, wall = _u(rng, 0.25, 0.4), _u(rng, 0.075, 0.095)
    flare = _u(rng, 0.55, 0.85)  # how soon the wall reaches the rim's radius
    if style == "ring":
        z0 = _u(rng, 0.04, 0.07)
        ring_r = bottom * _u(rng, 0.9, 1.2)
        band = _u(rng, 0.07, 0.09)
        foot = m3d.Manifold.revolve(m3d.CrossSection.square((band, z0 + 0.02)).translate((ring_r - band, 0.0)),
                                    SEGMENTS)
        parts, landmarks = [foot], {"foot": [ring_r - band / 2, 0.0, z0]}
        params = dict(foot_radius=ring_r, foot_height=z0, foot_band=band)
    else:
        tf, rf = _u(rng, 0.05, 0.07), _u(rng, 0.2, 0.3)
        rs, ls = _u(rng, 0.065, 0.085), _u(rng, 0.15, 0.3)
        z0 = tf + ls
        parts = [_revolve([0.0, tf, tf + 0.03, z0 * 0.6, z0 + 0.03], [rf, rf * 0.9, rs * 1.4, rs, rs * 1.6])]
        landmarks = {"neck": [0.0, 0.0, tf + ls * 0.6]}
        params = dict(foot_radius=rf, foot=tf, stem_radius=rs, stem_length=ls)
    heights = [z0, z0 + hb * 0.35, z0 + hb * flare, z0 + hb]
    radii = [bottom, bottom + (rim - bottom) * 0.6, rim * 0.97, rim]
    parts.append(_vessel(heights, radii, wall))
    params.update(style=style, rim_radius=rim, bottom_radius=bottom, bowl_height=hb, wall=wall, flare=flare)
    landmarks["rim"] = [rim - wall / 2, 0.0, z0 + hb]
    return _union(parts), params, landmarks


def vase(rng: np.random.Generator):
    """A hollow, open-topped vase: a wide body, a shoulder, a narrow neck and a flaring lip; the neck (the thinnest
    ring of wall) is the weak spot."""
    rb, wall = _u(rng, 0.22, 0.32), _u(rng, 0.075, 0.09)
    rn = wall + _u(rng, 0.045, 0.07)  # outer neck radius: the cavity stays open through it
    zb, zn = _u(rng, 0.25, 0.45), _u(rng, 0.68, 0.8)
    lip = rn + _u(rng, 0.04, 0.1)
    foot = rb * _u(rng, 0.55, 0.8)
    heights = [0.0, zb, zb + (zn - zb) * 0.6, zn, 1.0]
    radii = [foot, rb, (rb + rn) / 2, rn, lip]
    params = dict(body_radius=rb, body_height=zb, neck_radius=rn, neck_height=zn, lip_radius=lip, foot_radius=foot,
                  wall=wall)
    return _vessel(heights, radii, wall, samples=60), params, {"neck": [0.0, 0.0, zn]}


def bucket(rng: np.random.Generator):
    """A hollow open pail with a loop handle (bail) over the top, held at two lugs: the bail snaps off at a lug or
    breaks along its arc."""
    h, r_top = _u(rng, 0.5, 0.65), _u(rng, 0.28, 0.36)
    r_bottom, wall = r_top * _u(rng, 0.7, 0.95), _u(rng, 0.075, 0.09)
    body = _vessel([0.0, h], [r_bottom, r_top], wall, samples=4)
    zl = h * _u(rng, 0.8, 0.9)  # lug height
    r_lug = r_bottom + (r_top - r_bottom) * zl / h  # outer wall radius there
    gap, minor = _u(rng, 0.04, 0.07), _u(rng, 0.058, 0.072)  # a squashed or thinner arc falls apart in the tet mesh
    major = r_lug + gap
    arc = m3d.Manifold.revolve(m3d.CrossSection.circle(minor, SEGMENTS).translate((major, 0.0)), SEGMENTS, 180.0)
    bail = arc.rotate((90.0, 0.0, 0.0)).translate((0.0, 0.0, zl))
    parts = [body, bail]
    lug_w, lug_h = _u(rng, 0.08, 0.11), _u(rng, 0.09, 0.13)
    for sx in (-1, 1):
        x0, x1 = sorted((sx * (r_lug - wall / 2), sx * (major + minor * 1.3)))
        parts.append(_box((x0, -lug_w / 2, zl - lug_h * 0.6), (x1, lug_w / 2, zl + lug_h * 0.4)))
    params = dict(height=h, top_radius=r_top, bottom_radius=r_bottom, wall=wall, lug_height=zl, bail_major=major,
                  bail_minor=minor, lug_width=lug_w, lug_height_size=lug_h)
    return _union(parts), params, {"handle": [0.0, 0.0, zl + major], "lug": [major, 0.0, zl]}


def lamp(rng: np.random.Generator):
    """A desk or floor lamp of separate overlapping parts: a weighted base, a thin pole (straight or with an
    elbow) and a shade or head: the pole snaps at the base, at the elbow or under the head."""
    rb, tb = _u(rng, 0.16, 0.25), _u(rng, 0.06, 0.1)
    base = _revolve([0.0, tb * 0.6, tb], [rb, rb * 0.95, rb * _u(rng, 0.5, 0.8)], samples=8)
    rp = _u(rng, 0.052, 0.065)
    lp = _u(rng, 0.45, 0.7)
    elbow = bool(rng.random() < 0.5)
    bottom = np.array([0.0, 0.0, tb * 0.5])
    top = np.array([0.0, 0.0, tb + lp])
    parts = [base, _rod(bottom, top, rp)]
    landmarks = {"pole_base": [0.0, 0.0, tb]}
    if elbow:
        angle = np.deg2rad(_u(rng, 30, 70))
        arm = _u(rng, 0.25, 0.4)
        end = top + arm * np.array([np.sin(angle), 0.0, np.cos(angle)])
        parts += [_ball(top, rp * 1.5), _rod(top, end, rp * _u(rng, 0.85, 1.0))]
        landmarks["elbow"] = top.tolist()
        top, direction = end, np.array([np.sin(angle), 0.0, np.cos(angle)]) * 0.3 + np.array([0.0, 0.0, -1.0])
    else:
        direction = np.array([0.0, 0.0, 1.0])
    direction /= np.linalg.norm(direction)
    head = ["shade", "dome", "ball"][int(rng.integers(0, 3))]
    size = _u(rng, 0.14, 0.22)
    if head == "shade":  # a solid frustum over the end of the pole, wide end away from it
        hs = _u(rng, 0.18, 0.28)
        start = top - direction * hs * 0.3
        parts.append(_rod(start, start + direction * hs, size * _u(rng, 0.45, 0.7), size))
    elif head == "dome":
        parts.append(_ball(top + direction * size * 0.4, size, (1.0, 1.0, _u(rng, 0.5, 0.8))))
    else:
        parts.append(_ball(top + direction * size * 0.6, size * 0.8))
    landmarks["head"] = top.tolist()
    params = dict(base_radius=rb, base_height=tb, pole_radius=rp, pole_length=lp, elbow=elbow, head=head,
                  head_size=size)
    return _union(parts), params, landmarks


def cup(rng: np.random.Generator):
    """A hollow open cup with a ring handle whose two ends sink half-way into the wall. The handle's tube ranges
    from thinner than the wall to as thick, so the physics takes the handle off at its roots or breaks the wall
    (the mug of dataset v1 has a solid body, so its handle is always the weak spot)."""
    r, h = _u(rng, 0.25, 0.36), _u(rng, 0.6, 0.95)
    wall = _u(rng, 0.075, 0.11)
    body = _vessel([0.0, h], [r, r * _u(rng, 1.0, 1.12)], wall, samples=4)
    minor = wall * _u(rng, 0.45, 0.75)  # the tube's radius: its diameter 0.9-1.5 x the wall
    major, zc = _u(rng, 0.15, 0.22) * h / 0.75, _u(rng, 0.45, 0.6) * h
    ring = m3d.Manifold.revolve(m3d.CrossSection.circle(minor, SEGMENTS).translate((major, 0.0)), SEGMENTS)
    inside = r - wall / 2  # the handle's ends stop half-way into the wall, as on a glued handle
    handle = ring.rotate((90.0, 0.0, 0.0)).translate((r + major * 0.1, 0.0, zc)) - _rod((0, 0, -1), (0, 0, 2), inside)
    params = dict(radius=r, height=h, wall=wall, handle_major=major, handle_minor=minor, handle_height=zc)
    return _union([body, handle]), params, {"handle": [r + major * 1.1, 0.0, zc]}


def stand(rng: np.random.Generator):
    """A thin slab on three or four thin legs (side table, plant stand, stool): legs thinner than dataset v1's
    tables, so they snap off at the top or along their length."""
    round_top = bool(rng.random() < 0.4)
    legs_count = 3 if round_top and rng.random() < 0.5 else 4
    w, h = _u(rng, 0.6, 1.0), _u(rng, 0.55, 1.0)
    d = w if round_top else w * _u(rng, 0.55, 1.0)
    top, leg = _u(rng, 0.065, 0.09), _u(rng, 0.07, 0.09)
    inset = leg / 2 + _u(rng, 0.02, 0.1)
    if round_top:
        slab = m3d.Manifold.cylinder(top, w / 2, w / 2, SEGMENTS * 2).translate((0.0, 0.0, h))
        angles = 2 * np.pi * (np.arange(legs_count) + 0.5) / legs_count
        feet = [((w / 2 - inset) * np.cos(a), (w / 2 - inset) * np.sin(a)) for a in angles]
    else:
        slab = _box((-w / 2, -d / 2, h), (w / 2, d / 2, h + top))
        feet = [(sx * (w / 2 - inset), sy * (d / 2 - inset)) for sx in (-1, 1) for sy in (-1, 1)]
    splay = _u(rng, 0.0, 0.06)  # legs lean outwards a little at the floor
    parts = [slab]
    for x, y in feet:
        out = np.array([x, y]) / max(np.hypot(x, y), 1e-9) * splay
        parts.append(_rod((x + out[0], y + out[1], 0.0), (x, y, h + 1e-3), leg / 2))
    params = dict(width=w, depth=d, height=h, top=top, leg=leg, inset=inset, legs=legs_count, round_top=round_top,
                  splay=splay)
    return _union(parts), params, {"leg_top": [feet[0][0], feet[0][1], h]}


FAMILIES: dict[str, Callable] = {
    "hourglass": hourglass,
    "dumbbell": dumbbell,
    "table": table,
    "chair": chair,
    "mug": mug,
    "wineglass": wineglass,
    "bottle": bottle,
    "ring": ring,
    "creature": creature,
    "tree": tree,
    # issue 11: appended after the ten of dataset v1 (seeds follow this order, so it is append-only)
    "shelf": shelf,
    "frame": frame,
    "bowl": bowl,
    "vase": vase,
    "bucket": bucket,
    "lamp": lamp,
    # issue 11, weak spots: a hollow cup with a handle, thin slabs on thin legs
    "cup": cup,
    "stand": stand,
}

# The families of dataset v1 (generator version 1): GeneratorConfig's default, so it stays byte-identical.
V1_FAMILIES: tuple[str, ...] = ("hourglass", "dumbbell", "table", "chair", "mug", "wineglass", "bottle", "ring",
                                "creature", "tree")


# ---------------------------------------------------------------------------------------------- normalisation


def solid_from_manifold(manifold: m3d.Manifold) -> Solid:
    """Solid from a manifold3d Manifold (its triangles are already counter-clockwise seen from outside)."""
    if manifold.status() != m3d.Error.NoError or manifold.is_empty():
        raise ValueError(f"invalid manifold: {manifold.status()}")
    mesh = manifold.to_mesh64()
    positions = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    return Solid(np.ascontiguousarray(positions), np.asarray(mesh.tri_verts, dtype=np.int64))


def normalise(solid: Solid) -> tuple[Solid, np.ndarray, float]:
    """Move the bounding box's centre to the origin and scale its longest side to 1.

    Returns the normalised solid and the (offset (3,), scale) that map a point p to (p - offset) * scale.
    """
    lo, hi = solid.bounds
    offset, scale = (lo + hi) / 2, 1.0 / float((hi - lo).max())
    return Solid((solid.positions - offset) * scale, solid.triangles, solid.corner_uvs, solid.corner_normals), \
        offset, scale


def make_shape(family: str, seed: int) -> Shape:
    """A member of `family` drawn with `seed`, in the unit-cube frame."""
    if family not in FAMILIES:
        raise KeyError(f"unknown shape family {family!r}; known: {', '.join(FAMILIES)}")
    manifold, params, landmarks = FAMILIES[family](np.random.default_rng(seed))
    solid, offset, scale = normalise(solid_from_manifold(manifold))
    landmarks = {k: (np.asarray(v, float) - offset) * scale for k, v in landmarks.items()}
    return Shape(family, params, solid, landmarks)


def load_mesh(path: str | Path, *, normalised: bool = True) -> Shape:
    """A closed triangle mesh from a file trimesh can read (.obj, .stl, .ply, ...), in the unit-cube frame
    (or in its own frame with `normalised=False`).

    The mesh is passed through manifold3d, which rejects open or non-manifold input with a clear error.
    """
    import trimesh

    mesh = trimesh.load(str(path), force="mesh", process=True, skip_materials=True)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)  # texture seams would otherwise leave the mesh open
    try:
        manifold = manifold_of(m3d.Mesh(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32)))
    except NotAManifold as error:
        raise ValueError(f"{path}: not a closed manifold mesh ({error})") from None
    if manifold.is_empty():
        raise ValueError(f"{path}: an empty mesh")
    solid = solid_from_manifold(manifold)
    if solid.volume < 0:
        solid = Solid(solid.positions, solid.triangles[:, ::-1].copy())
    if normalised:
        solid, _, _ = normalise(solid)
    return Shape("mesh", {"path": Path(path).name}, solid)
