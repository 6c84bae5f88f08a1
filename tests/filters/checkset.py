"""A labelled check set for the filters, built from the synthetic source.

Each case is (category, expected family or None, Sample). Degradations are applied to sharp renders at
640×480: motion blur (line kernels at 0°/45°/90°/135°, 15–35 px), defocus (Gaussian σ 3 and 5 px), exposure
changes in linear light (EV +3, +4 over; −7, −8 under), and a night-like view (EV −4 with a few lamps) that is
dark but correct; depth in millimetres and depth on 1.6 % of the pixels of a dense source.
Camera-pitch cases are rendered at 70–90° down (top-down), 30–45° (oblique) and 5° (forward),
each once with gravity and once without, so both kinds of evidence are exercised.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from adapters import synthetic
from curate.geometry import fov_to_focal, make_intrinsics

SIZE = (640, 480)
KEEP = None


def _render(unit: str, pose: np.ndarray, *, textured: bool = True, name: str = "") -> synthetic.Sample:
    scene = synthetic.build_scene(unit, 0)
    w, h = SIZE
    f = fov_to_focal(60.0, w)
    k = make_intrinsics(f, f, (w - 1) / 2, (h - 1) / 2)
    rgb, depth = synthetic.render(scene, pose, k, h, w, np.random.default_rng(1), textured=textured)
    return synthetic.Sample(
        key=f"check/{unit}/{name or 'view'}", rgb=rgb, depth=depth, intrinsics=k, label_type="synthetic",
        metric=True, source="check", scene=unit, domain="indoor", cam_to_world=pose,
        gravity=pose[:3, :3].T @ np.array([0.0, 0.0, -1.0]),
    )


def _free_position(unit: str, height: float) -> np.ndarray:
    scene = synthetic.build_scene(unit, 0)
    solids = [p for p in scene.primitives if p.kind in ("box", "sphere")]
    for x in np.linspace(-1.5, 1.5, 7):
        for y in np.linspace(-1.5, 1.5, 7):
            position = np.array([x, y, height])
            if not any(p.contains(position, 0.3) for p in solids):
                return position
    raise RuntimeError(f"no free camera position in {unit}")


def pitched(unit: str, pitch_deg: float, yaw_deg: float = 30.0) -> synthetic.Sample:
    position = _free_position(unit, 1.6)
    yaw, pitch = math.radians(yaw_deg), math.radians(-pitch_deg)
    aim = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])
    return _render(unit, synthetic.look_at(position, position + aim), name=f"pitch{int(pitch_deg)}")


def motion_blur(rgb: np.ndarray, length: int, angle_deg: float) -> np.ndarray:
    import cv2

    kernel = np.zeros((length, length), np.float32)
    kernel[length // 2, :] = 1.0
    rotation = cv2.getRotationMatrix2D(((length - 1) / 2, (length - 1) / 2), angle_deg, 1.0)
    kernel = cv2.warpAffine(kernel, rotation, (length, length))
    return cv2.filter2D(rgb, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)


def exposure(rgb: np.ndarray, ev: float) -> np.ndarray:
    linear = (rgb.astype(np.float64) / 255.0) ** 2.2 * 2.0**ev
    return (np.clip(linear, 0, 1) ** (1 / 2.2) * 255.0 + 0.5).astype(np.uint8)


def night(rgb: np.ndarray) -> np.ndarray:
    import cv2

    dark = exposure(rgb, -4.0)
    h, w = dark.shape[:2]
    for i in range(5):  # a few street lamps / lit windows
        cv2.circle(dark, (int(w * (0.15 + 0.17 * i)), int(h * 0.3)), 9, (255, 240, 200), -1)
    return dark


def with_rgb(sample, rgb: np.ndarray, name: str):
    return dataclasses.replace(sample, rgb=rgb, key=f"{sample.key}_{name}")


def build() -> list[tuple[str, str | None, object]]:
    """All cases: (category, family that must drop it or None, sample)."""
    units = ["room_0000", "street_0001", "tabletop_0002", "room_0003", "street_0004", "tabletop_0005"]
    cases = []
    for unit in units:
        position_pose = synthetic._camera_pose(synthetic.build_scene(unit, 0), np.random.default_rng(7))
        sharp = _render(unit, position_pose, name="sharp")
        cases.append(("sharp_textured", KEEP, sharp))
        cases.append(("sharp_textureless", KEEP, _render(unit, position_pose, textured=False, name="plain")))
        for length in (15, 25, 35):
            for angle in (0, 45, 90, 135):
                cases.append(("motion_blur", "blur", with_rgb(sharp, motion_blur(sharp.rgb, length, angle),
                                                              f"motion{length}_{angle}")))
        import cv2

        for sigma in (3.0, 5.0):
            defocused = cv2.GaussianBlur(sharp.rgb, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
            cases.append(("defocus", "blur", with_rgb(sharp, defocused, f"defocus{sigma:g}")))
        for ev in (3.0, 4.0):
            cases.append(("over_exposed", "exposure", with_rgb(sharp, exposure(sharp.rgb, ev), f"ev{ev:g}")))
        for ev in (-7.0, -8.0):
            cases.append(("under_exposed", "exposure", with_rgb(sharp, exposure(sharp.rgb, ev), f"evm{-ev:g}")))
        cases.append(("dark_night", KEEP, with_rgb(sharp, night(sharp.rgb), "night")))
        cases.append(("depth_in_millimetres", "depth_range",
                      dataclasses.replace(sharp, depth=sharp.depth * np.float32(1000), key=sharp.key + "_mm")))
        sparse = np.full_like(sharp.depth, np.nan)
        sparse[::8, ::8] = sharp.depth[::8, ::8]  # 1.6 % of the pixels, for a dense source
        too_sparse = dataclasses.replace(sharp, depth=sparse, key=sharp.key + "_sparse")
        cases.append(("depth_too_sparse", "coverage", too_sparse))
    for unit in ("room_0000", "room_0003", "tabletop_0002", "tabletop_0005"):
        for category, family, pitches in (("topdown", "topdown", (70, 80, 90)), ("oblique", KEEP, (30, 45)),
                                          ("forward", KEEP, (5,))):
            for pitch in pitches:
                view = pitched(unit, pitch)
                cases.append((category + "_gravity", family, view))
                blind = dataclasses.replace(view, gravity=None, key=view.key + "_nogravity")
                cases.append((category + "_geometry", family, blind))
    return cases


def family_decisions(sample, values: dict) -> tuple[dict[str, str | None], str | None]:
    """Each family's own decision on a sample, and the chain's first reason."""
    import filters

    _, scores, first = filters.evaluate(sample, values)
    own = {}
    for family in filters.CHAIN:
        prefix = family.NAME + "."
        mine = {k[len(prefix):]: v for k, v in scores.items() if k.startswith(prefix)}
        own[family.NAME] = family.decide(mine, filters.family_thresholds(values, family.NAME))
    return own, first


def quality(cases, values: dict) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
    """Per family: precision and recall; per category: share dropped by its family (or by any, for keeps).

    A family firing on a case that another family is meant to drop (coverage after the depth range has
    invalidated millimetre depth, say) is neither a hit nor a false drop: that sample is bad either way."""
    import filters

    counts = {f.NAME: {"tp": 0, "fp": 0, "fn": 0} for f in filters.CHAIN}
    categories: dict[str, list[bool]] = {}
    for category, expected, sample in cases:
        own, first = family_decisions(sample, values)
        for name, reason in own.items():
            hit = reason is not None
            if expected == name:
                counts[name]["tp" if hit else "fn"] += 1
            elif hit and expected is None:
                counts[name]["fp"] += 1
        ok = first is None if expected is None else own[expected] is not None
        categories.setdefault(category, []).append(ok)
    per_family = {}
    for name, c in counts.items():
        positives, predicted = c["tp"] + c["fn"], c["tp"] + c["fp"]
        per_family[name] = {
            "precision": c["tp"] / predicted if predicted else float("nan"),
            "recall": c["tp"] / positives if positives else float("nan"),
            "positives": positives, "false_drops": c["fp"],
        }
    per_category = {k: {"correct": sum(v) / len(v), "n": len(v)} for k, v in categories.items()}
    return per_family, per_category
