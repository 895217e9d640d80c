"""`gspd bench compare` (the paper's Table 1 on our rig) and `gspd bench tick` (per-tick compute time).

Offline tools: they design controllers with the LMI toolchain (cvxpy) before running; the pipeline
they time is the run path, which imports neither cvxpy nor matplotlib.
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np

from .config import Config
from .control.pipeline import CONFIGURATIONS, Pipeline


def write_designs(cfg: Config, directory: Path) -> dict[str, Path]:
    """Design the mixed and the pure H∞ inner loops on the same model and weights; the artifacts' paths."""
    from .design.artifact import write_artifact
    from .design.rig import design_rig

    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    out = {}
    for kind in ("mixed", "hinf"):
        c = type(cfg)({**cfg.raw, "design": {**cfg["design"], "kind": kind}}, cfg.source)
        rd = design_rig(c)
        out[kind] = directory / f"controller-{kind}.json"
        write_artifact(out[kind], rd.K, fingerprint=c.design_fingerprint(), rig=c["rig"]["name"], kind=kind, summary=rd.summary())
    return out


def design_artifacts(cfg: Config, directory: Path) -> dict[str, object]:
    """`write_designs`, loaded back."""
    from .design.artifact import load_artifact

    return {kind: load_artifact(path) for kind, path in write_designs(cfg, directory).items()}


METRICS = ("effort_rms", "effort_rate_rms", "control_moment_rms", "power_mean", "tracking_rms", "tracking_max",
           "disturbance_rms")


def compare(cfg: Config, scenario, *, duration: float | None = None, seeds: int = 3, json_out: Path | None = None,
            plot_out: Path | None = None, workdir: Path | None = None, log=print) -> list[dict]:
    """Every configuration on `scenario`, each over `seeds` noise realizations (the scenario's seed
    and the next ones): a closed loop's 20 s figures move by ±5–10 % with a 1e-4 rad change in one
    command, so a single run cannot rank controllers closer than that. Rows hold the means and,
    per metric, the [min, max] over the seeds."""
    from .closedloop import metrics, pulses_in_limits, reference_of, run

    duration = duration or scenario["duration"] or 20.0
    workdir = workdir or Path(".")
    log("designing the mixed H2/H-inf and the pure H-inf inner loops (same model and weights) ...")
    arts = design_artifacts(cfg, workdir)
    ref = reference_of(scenario)
    rows, runs = [], {}
    for name in CONFIGURATIONS:
        art = arts[name.split("/")[1]] if "/" in name else None
        t0 = time.perf_counter()
        per_seed, in_limits, mpc = [], True, None
        for j in range(seeds):
            r = run(cfg, scenario, Pipeline(cfg, name, art, reference=ref), duration, seed=scenario["seed"] + j)
            per_seed.append(metrics(r))
            in_limits &= pulses_in_limits(r, cfg)
            if j == 0:
                runs[name] = r
            if "mpc" in r.stats:
                s = r.stats["mpc"]
                mpc = {k: (mpc or {}).get(k, 0) + v for k, v in (("solves", s.solves), ("fallbacks", s.fallbacks),
                                                                   ("weight_updates", s.weight_updates))}
        m = {k: float(np.mean([p[k] for p in per_seed])) for k in METRICS}
        m.update({f"{k}_range": [float(min(p[k] for p in per_seed)), float(max(p[k] for p in per_seed))] for k in METRICS})
        m["per_axis_tracking_rms"] = per_seed[0]["per_axis_tracking_rms"]
        m["configuration"] = name
        m["seeds"] = seeds
        m["pulses_in_limits"] = in_limits
        m["wall_s"] = time.perf_counter() - t0
        if mpc is not None:
            m["mpc"] = mpc
        rows.append(m)
        tr = m["tracking_rms_range"]
        log(f"{name:12s} effort_rms {m['effort_rms']:6.3f} deg  moment_rms {m['control_moment_rms']:6.2f} mN·m  "
            f"power {m['power_mean']:6.3f} W  rate_rms {m['effort_rate_rms']:6.1f} deg/s  tracking_rms {m['tracking_rms']:6.3f} [{tr[0]:.3f}, {tr[1]:.3f}]  "
            f"tracking_max {m['tracking_max']:6.3f}  disturbance_rms {m['disturbance_rms']:6.3f}")
    base = next(r for r in rows if r["configuration"] == "nlpid")
    for r in rows:
        r["improvement_pct"] = 100.0 * (base["effort_rms"] - r["effort_rms"]) / base["effort_rms"]
        r["tracking_improvement_pct"] = 100.0 * (base["tracking_rms"] - r["tracking_rms"]) / base["tracking_rms"]
    doc = {"scenario": scenario.source, "duration_s": duration, "seeds": seeds, "units": "deg, deg/s", "rows": rows}
    if json_out:
        Path(json_out).write_text(json.dumps(doc, indent=1))
    if plot_out:
        from .plots import compare_grid

        rms = {r["configuration"]: r["per_axis_tracking_rms"] for r in rows}
        compare_grid(runs, rms, Path(plot_out), title=f"gspd bench compare: tracking error per axis, the table's tracking RMS "
                     f"({Path(scenario.source).name}, seed {scenario['seed']}; the table averages {seeds} seed(s))")
    return rows


def tick(cfg: Config, *, seconds: float = 20.0, json_out: Path | None = None, workdir: Path | None = None, log=print) -> dict:
    """Per-stage tick times over a lockstep run of ID-MPC/H2-H∞, and the MPC against cvxpy per tick."""
    from .closedloop import host_setup, reference_of
    from firmware_protocol import ssc32
    from sim.lockstep import Lockstep
    from sim.scenario import SCENARIO_DIR, load_scenario

    sc = load_scenario(SCENARIO_DIR / "compare.toml")
    arts = design_artifacts(cfg, workdir or Path("."))
    pipe = Pipeline(cfg, "idmpc/mixed", arts["mixed"], reference=reference_of(sc), profile=True)
    rig = Lockstep(sc)
    dec = host_setup(rig, cfg)
    pipe.start([1500, 1500, 1500])
    n = int(seconds / pipe.dt)
    times = {s: np.zeros(n) for s in pipe.stats.stage_ns}
    mpc_ticks = np.zeros(n, dtype=bool)
    recorded = []  # every QP the run solved: (P data, q, l, u, OSQP update+solve ns, solution)
    angles, rates = np.zeros(3), np.zeros(3)
    for k in range(n):
        rig.advance(pipe.dt)
        fr = dec.feed(rig.read("ahrs"))
        if fr:
            angles[:], rates[:] = fr[-1].slots[0], fr[-1].slots[1]
        solves = pipe.mpc.stats.solves
        pulses = pipe.tick(angles, rates, bool(fr))
        t0 = time.perf_counter_ns()
        wire = ssc32.encode_pulses(dict(zip((0, 1, 2), pulses)))
        enc = time.perf_counter_ns() - t0
        rig.write("servo", wire)
        pipe.after_send()  # with mpc.solve_ahead the next outer tick's QP is solved here
        mpc_ticks[k] = pipe.mpc.stats.solves > solves
        if mpc_ticks[k]:
            m = pipe.mpc
            recorded.append((m.P.data.copy(), m.qv.copy(), m.l.copy(), m.u.copy(), m.stats.solve_ns_last, m.u_plan[:, 0].copy()))
        for s, v in pipe.stats.stage_ns.items():
            times[s][k] = v
        times["total"][k] += enc
    skip = int(1.0 / pipe.dt)  # leave out the first second (warm-up, imports, first factorization)
    res = {}
    for s, v in times.items():
        v = v[skip:] / 1e3
        res[s] = {"p50_us": float(np.percentile(v, 50)), "p99_us": float(np.percentile(v, 99)), "max_us": float(v.max())}
    outer = (times["outer"] + times["ahead"])[skip:][mpc_ticks[skip:]] / 1e3
    res["outer_mpc_ticks"] = {"p50_us": float(np.percentile(outer, 50)), "p99_us": float(np.percentile(outer, 99)), "max_us": float(outer.max())}
    recorded = recorded[int(len(recorded) * skip / n):]
    res["mpc_vs_cvxpy"] = _cvxpy_ratio(pipe, recorded)
    res["mpc_peers"] = _peer_solves(pipe, recorded)
    for s, v in res.items():
        if "p50_us" in v:
            log(f"{s:16s} p50 {v['p50_us']:8.1f} us   p99 {v['p99_us']:8.1f} us   max {v['max_us']:8.1f} us")
    r = res["mpc_vs_cvxpy"]
    log(f"MPC solve ({r['solves']} QPs of the run): OSQP update+solve p50 {r['osqp_p50_us']:.0f} us vs the same QPs "
        f"through cvxpy (Parameters, OSQP, same settings) p50 {r['cvxpy_p50_us']:.0f} us: {r['ratio_p50']:.1f}x faster; "
        f"max |Δu0| {r['max_du']:.2e} rad")
    for name, r in res["mpc_peers"].items():
        if not r["available"]:
            log(f"  {name:15s} not timed: {r['reason']}")
            continue
        log(f"  {name:15s} the same QPs: p50 {r['p50_us']:.0f} us, p99 {r['p99_us']:.0f} us "
            f"(OSQP's p50 in the run is {r['osqp_over_peer_p50']:.2f}x that); max |Δu0| vs OSQP {r['max_du']:.2e} rad, {r['failed']} failed")
    if json_out:
        Path(json_out).write_text(json.dumps(res, indent=1))
    return res


def _dense_qps(pipe: Pipeline, recorded: list) -> list[tuple]:
    """The recorded QPs as dense (H, q, l, u, OSQP's first moves), infinite bounds as ±1e30."""
    import scipy.sparse as sp

    Pu = pipe.mpc.P.copy()
    out = []
    for pdata, q, l, u, _, u0 in recorded:
        Pu.data[:] = pdata
        H = (Pu + sp.triu(Pu, 1).T).toarray()
        out.append((0.5 * (H + H.T), q, np.clip(l, -1e30, 1e30), np.clip(u, -1e30, 1e30), u0))
    return out


def _daqp(A: np.ndarray):
    import daqp  # the peers extra: pip install 'gspd[peers]'

    sense = np.zeros(A.shape[0], dtype=np.int32)
    return lambda H, q, l, u: (lambda r: r[0] if r[2] >= 1 else None)(daqp.solve(H, q, A, u, l, sense))


def _casadi_qpoases(A: np.ndarray):
    import casadi  # the peers extra

    nvar = A.shape[1]
    solver = casadi.conic("mpc", "qpoases", {"h": casadi.Sparsity.dense(nvar, nvar), "a": casadi.DM(A).sparsity()},
                          {"printLevel": "none", "error_on_fail": False})
    Adm = casadi.DM(A)

    def solve(H, q, l, u):
        r = solver(h=H, g=q, a=Adm, lba=l, uba=u)
        return None if not solver.stats()["success"] else np.asarray(r["x"]).ravel()
    return solve


PEERS = {"daqp": _daqp, "casadi/qpOASES": _casadi_qpoases}  # dual active-set (DAQP); CasADi's conic interface


def _peer_solves(pipe: Pipeline, recorded: list) -> dict:
    """The run's QPs re-solved by the peers a user would pick for MPC, each to its own default
    accuracy (active-set solvers stop at an exact vertex: tighter than OSQP's eps 1e-3), timed per
    call from Python as the pipeline calls OSQP. A peer that is not installed says so."""
    mpc = pipe.mpc
    A = mpc._A.toarray()
    qps = _dense_qps(pipe, recorded)
    t_osqp = np.median([r[4] for r in recorded]) * 1e-3
    first = [a * mpc.nz for a in range(3)]
    out = {}
    for name, make in PEERS.items():
        try:
            solve = make(A)
        except ImportError as exc:
            out[name] = {"available": False, "reason": f"{exc.name} is not installed (pip install 'gspd[peers]')"}
            continue
        times, du, failed = [], 0.0, 0
        for H, q, l, u, u0 in qps:
            t0 = time.perf_counter()
            z = solve(H, q, l, u)
            times.append(time.perf_counter() - t0)
            if z is None:
                failed += 1
            else:
                du = max(du, float(np.max(np.abs(z[first] - u0))))
        t = np.array(times) * 1e6
        out[name] = {"available": True, "p50_us": float(np.median(t)), "p99_us": float(np.percentile(t, 99)),
                     "osqp_over_peer_p50": float(t_osqp / np.median(t)), "max_du": du, "failed": failed, "solves": len(qps)}
    return out


def _cvxpy_ratio(pipe: Pipeline, recorded: list) -> dict:
    """The same QPs the run solved (same P, q, A, l, u, tick by tick) re-solved through cvxpy with
    Parameters and OSQP at the same settings, against OSQP's update+solve timed inside the run."""
    import cvxpy as cp
    import scipy.sparse as sp

    mpc = pipe.mpc
    A = mpc._A
    nvar = A.shape[1]
    Pp = cp.Parameter((nvar, nvar), PSD=True)
    z = cp.Variable(nvar)
    qp, lp, up = cp.Parameter(nvar), cp.Parameter(A.shape[0]), cp.Parameter(A.shape[0])
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, Pp) + qp @ z), [A @ z >= lp, A @ z <= up])
    t_cvx, du = [], 0.0
    Pu = mpc.P.copy()
    for pdata, q, l, u, _, u0 in recorded:
        Pu.data[:] = pdata
        Pfull = (Pu + sp.triu(Pu, 1).T).toarray()
        qp.value, lp.value, up.value = q, np.where(np.isfinite(l), l, -1e9), np.where(np.isfinite(u), u, 1e9)
        Pp.value = 0.5 * (Pfull + Pfull.T)
        t0 = time.perf_counter()
        prob.solve(solver=cp.OSQP, warm_start=True, polish=False, eps_abs=1e-3, eps_rel=1e-3, max_iter=4000, adaptive_rho_interval=25)
        t_cvx.append(time.perf_counter() - t0)
        if z.value is not None:
            du = max(du, float(np.max(np.abs(z.value[[a * mpc.nz for a in range(3)]] - u0))))
    t_osqp = np.array([r[4] for r in recorded]) * 1e-9
    o, c = np.median(t_osqp) * 1e6, np.median(t_cvx) * 1e6
    return {"osqp_p50_us": float(o), "cvxpy_p50_us": float(c), "ratio_p50": float(c / o), "max_du": du, "solves": len(recorded)}


def main_compare(args) -> int:
    from .config import load_config
    from sim.scenario import SCENARIO_DIR, load_scenario

    cfg = load_config(args.config)
    sc = load_scenario(args.scenario or SCENARIO_DIR / "compare.toml")
    from .cli import out_dir, out_file

    json_out = out_file(args.json, "--json") if args.json else None
    plot_out = out_file(args.plot, "--plot") if args.plot else None
    compare(cfg, sc, duration=args.duration, seeds=args.seeds, json_out=json_out, plot_out=plot_out,
            workdir=out_dir(args.workdir, "--workdir"), log=lambda s: print(s, flush=True))
    return 0


def main_tick(args) -> int:
    from .config import load_config

    from .cli import out_dir, out_file

    cfg = load_config(args.config)
    json_out = out_file(args.json, "--json") if args.json else None
    tick(cfg, seconds=args.seconds, json_out=json_out, workdir=out_dir(args.workdir, "--workdir"),
         log=lambda s: print(s, flush=True))
    return 0

