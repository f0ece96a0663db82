"""Are the flights of the shipped clips physically possible for the humanoid? In a flight (no
body near the floor) the centre of mass must fall freely: its height a parabola of curvature
-g, its horizontal velocity constant. A reference that floats or accelerates in the air can be
followed only approximately, whatever the policy.

    python benchmarks/flight_ballistics.py [CLIP ...]      (default: every clip of accad31)

A flight is a stretch of at least MIN_FRAMES frames with the clip's lowest geometry point over
AIRBORNE_M, rising over LIFT_M somewhere (the retarget's own height offsets stay under that).
Per flight it fits a parabola to the humanoid's centre of mass (its masses, the clip's joint
angles) and, as a check on the retarget, to the source's root joint (BVH hips, scaled as the
retarget scales them): ``g_eff`` is minus twice the height's quadratic coefficient (9.81 m/s^2
for a ballistic flight), ``a_xy`` the horizontal acceleration. Kinematics only: seconds.

Measured 2026-12-24 on the 31 ACCAD takes: the hops, leaps, skips and the cartwheel are
ballistic within 20 % (g_eff 8.0-11.0 m/s^2 for the humanoid, 8.0-9.9 for the source; a_xy
<= 2.5 m/s^2), so their failed experts (walk_leap_walk, cartwheel) do not face an impossible
reference. The three runs' flights (0.13-0.20 s) fall at 3.7-6.9 m/s^2 and accelerate by
1.6-5.6 m/s^2, in the source too (1.5-5.2 m/s^2 at its hips): not ballistic, but the gap a
ballistic body would open in such a flight is under |g - g_eff| T^2 / 8 = 3 cm, far inside the
0.5 m failure distance; the run experts' failures are not explained by it either.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from polymimic import humanoid
from polymimic.dataset import expand_clips, load_spec, resolve_clip
from polymimic.motion.clip import forward_kinematics, load_clip
from polymimic.motion.quality import source_for
from polymimic.motion.retarget import true_runs

AIRBORNE_M = 0.02
LIFT_M = 0.05
MIN_FRAMES = 4
G = 9.81


def centre_of_mass(model: mujoco.MjModel, qpos: np.ndarray) -> np.ndarray:
    """(T, 3) world centre of mass of the humanoid over qpos frames."""
    data = mujoco.MjData(model)
    com = np.zeros((len(qpos), 3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        com[t] = data.subtree_com[1]
    return com


def flights(lowest_z: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) frame ranges of the flights of a (T,) lowest-point height."""
    return [
        (int(s), int(e))
        for s, e in true_runs(lowest_z > AIRBORNE_M)
        if e - s >= MIN_FRAMES and lowest_z[s:e].max() > LIFT_M
    ]


def parabola(points: np.ndarray, fps: float) -> tuple[float, float]:
    """(g_eff, horizontal acceleration) of (n, 3) positions sampled at fps."""
    t = np.arange(len(points)) / fps
    acc = [2 * np.polyfit(t, points[:, k], 2)[0] for k in range(3)]
    return -acc[2], float(np.hypot(acc[0], acc[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("clips", nargs="*", default=["accad31"])
    names = expand_clips(ap.parse_args().clips)
    model = humanoid.load_model()
    specs = {s.name: s for s in load_spec()[0]}
    print(f"flights: lowest point over {AIRBORNE_M * 100:g} cm for >= {MIN_FRAMES} frames, "
          f"rising over {LIFT_M * 100:g} cm; ballistic: g_eff = {G} m/s^2, a_xy = 0")  # fmt: skip
    print(f"{'clip':18s} {'from s':>6s} {'for s':>6s} {'peak cm':>7s} {'g_eff CoM':>9s} "
          f"{'g_eff src':>9s} {'a_xy CoM':>8s}")  # fmt: skip
    for name in names:
        clip = load_clip(resolve_clip(name))
        *_, lowest = forward_kinematics(model, clip.qpos)
        low = lowest.min(axis=1)
        com = centre_of_mass(model, clip.qpos)
        spec = specs.get(name)
        src = None
        if spec is not None and spec.source.suffix.lower() == ".bvh":
            scaled = source_for(spec.source, clip.fps, spec.start_s, spec.end_s)
            src = scaled.positions[:, 0]  # the BVH root (hips)
        for s, e in flights(low):
            g_com, a_xy = parabola(com[s:e], clip.fps)
            g_src = f"{parabola(src[s:e], clip.fps)[0]:9.1f}" if src is not None else " " * 9
            print(f"{name:18s} {s / clip.fps:6.2f} {(e - s) / clip.fps:6.2f} "
                  f"{low[s:e].max() * 100:7.0f} {g_com:9.1f} {g_src} {a_xy:8.1f}")  # fmt: skip


if __name__ == "__main__":
    main()
