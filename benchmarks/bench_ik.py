"""IK latency for one 50-step action chunk, single- and dual-arm, against the control period.

Targets are smooth random trajectories: FK of sinusoidal joint paths inside the joint limits
(<= ~1.1 rad/s per joint), solved with the deployment settings (30 Hz control period, velocity
limits on, default tolerances). Prints median and p99 wall time per chunk.

    python benchmarks/bench_ik.py [--chunks 300] [--seed 0]
"""

from __future__ import annotations

import argparse
import platform
import time
from math import pi

import numpy as np

from kinematics.ik import DEFAULT_CONTROL_PERIOD, ArmIK, DualArmIK

HORIZON = 50


def smooth_joint_path(ik: ArmIK, rng: np.random.Generator) -> np.ndarray:
    amplitude = 0.3
    lo, hi = ik.lower_limits + amplitude + 0.1, ik.upper_limits - amplitude - 0.1
    center = rng.uniform(lo, hi)
    freq = rng.uniform(0.2, 0.6, ik.dof)
    phase = rng.uniform(0, 2 * pi, ik.dof)
    t = np.arange(HORIZON)[:, None] * DEFAULT_CONTROL_PERIOD
    return center + amplitude * np.sin(2 * pi * freq * t + phase)


def make_cases(solvers: list[ArmIK], rng: np.random.Generator, count: int):
    cases = []
    for _ in range(count):
        paths = [smooth_joint_path(ik, rng) for ik in solvers]
        cases.append(([ik.forward_kinematics(p) for ik, p in zip(solvers, paths, strict=True)],
                      [p[0] for p in paths]))
    return cases


def run(label: str, arms: tuple[str, ...], chunks: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    if len(arms) == 1:
        ik = ArmIK(arms[0])
        solvers = [ik]

        def solve(poses, q0):
            return ik.solve_chunk(poses[0], q0[0]).converged
    else:
        dual = DualArmIK(arms)
        solvers = list(dual.solvers)

        def solve(poses, q0):
            return dual.solve_chunk(poses, q0).converged

    cases = make_cases(solvers, rng, chunks)
    for poses, q0 in cases[:5]:  # warm-up
        solve(poses, q0)
    times, converged = [], []
    for poses, q0 in cases:
        t0 = time.perf_counter()
        ok = solve(poses, q0)
        times.append(time.perf_counter() - t0)
        converged.append(ok.mean())
    ms = np.array(times) * 1e3
    print(
        f"{label:<22} median {np.median(ms):6.2f} ms   p99 {np.percentile(ms, 99):6.2f} ms   "
        f"max {ms.max():6.2f} ms   steps converged {100 * np.mean(converged):6.2f} %"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--chunks", type=int, default=300, help="chunks per configuration")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    period_ms = DEFAULT_CONTROL_PERIOD * 1e3
    print(f"IK per {HORIZON}-step chunk, {args.chunks} chunks each; control period {period_ms:.1f} ms")
    print(f"python {platform.python_version()}, {platform.machine()}, {platform.processor() or 'cpu'}")
    for label, arms in (
        ("single ur5e", ("ur5e",)),
        ("single fr3", ("fr3",)),
        ("single piper", ("piper",)),
        ("dual piper + piper", ("piper", "piper")),
        ("dual ur5e + ur5e", ("ur5e", "ur5e")),
    ):
        run(label, arms, args.chunks, args.seed)


if __name__ == "__main__":
    main()
