"""Synthesis time of the default three-axis inner-loop design and of a 20-point Pareto sweep.

Targets (issue 3): <= 5 s and <= 60 s on this machine. Prints figures; not a pass/fail test.
"""

from __future__ import annotations

import time

from gspd.config import load_config
from gspd.design import pareto
from gspd.design.rig import design_rig


def main() -> None:
    cfg = load_config()
    t0 = time.perf_counter()
    rd = design_rig(cfg)
    t_design = time.perf_counter() - t0
    solver = sum(a.design.info.solve_time_s for a in rd.axes[:1])
    print(f"default 3-axis mixed H2/H-inf design: {t_design:.2f} s wall ({solver:.2f} s in the SDP solver; "
          f"{len({id(a.design) for a in rd.axes})} distinct axis problem(s)); discrete closed loop max |z| {rd.discrete.abscissa:.5f}")
    t0 = time.perf_counter()
    front = pareto.sweep(cfg, n=20, progress=False)
    t_sweep = time.perf_counter() - t0
    k = front.points[front.knee]
    print(f"20-point Pareto sweep (pitch axis): {t_sweep:.1f} s wall, {len(front.points)} designs, {len(front.failed)} failed; "
          f"knee at gamma {k.gamma_bound:.4g} = {k.gamma_bound / front.gamma_opt:.2f} x gamma_opt")


if __name__ == "__main__":
    main()
