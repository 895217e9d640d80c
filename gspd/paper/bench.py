"""`gspd bench paper`: seed 003's Table 1 and Fig. 9 reproduced on the paper's own model.

Five configurations (Table 1's rows) designed on the nominal gyro platform by gspd's toolchain, run
on the same trajectory with the same known disturbance and the same AHRS noise: the Table 1 case on
the nominal platform, the Fig. 9 case on a platform whose parameters differ from the design's.
Beside the paper's metric (control-moment RMS) every row reports its tracking, its command rate and
the part of its control moment the AHRS noise alone causes (the same loop, zero trajectory, zero
disturbance: the part a controller choice can save; the rest the task needs). The claims are
checked one by one; a sensitivity table re-runs the whole comparison with one parameter changed.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.optimize

from ..config import CONFIG
from ..design.errors import SynthesisError
from . import controllers as pc
from . import model as pm
from . import sim
from .params import case_from_dict

CONFIGURATIONS = ("nlpid", "mpc/hinf", "idmpc/hinf", "mpc/mixed", "idmpc/mixed")
# seed 003 Table 1: control effort RMS (units not given) and its "performance improvement with control
# effort increase", which is (NLPID − row) / NLPID
PAPER_TABLE1 = {"nlpid": 19.67, "mpc/hinf": 13.08, "idmpc/hinf": 14.17, "mpc/mixed": 10.91, "idmpc/mixed": 12.02}
PAPER_ORDER = ("mpc/mixed", "idmpc/mixed", "mpc/hinf", "idmpc/hinf", "nlpid")  # least effort first
# one parameter changed at a time: (label, overrides of the case)
SENSITIVITY = (
    ("rotor momentum H × 0.5", {"gyro": {"rotor_momentum_Nms": 0.5}}),
    ("rotor momentum H × 2", {"gyro": {"rotor_momentum_Nms": 2.0}}),
    ("platform inertia J × 0.5", {"gyro": {"platform_inertia_kgm2": 0.5}}),
    ("platform inertia J × 2", {"gyro": {"platform_inertia_kgm2": 2.0}}),
    ("AHRS noise × 3", {"run": {"noise_deg": 3.0, "gyro_noise_dps": 3.0}}),
    ("disturbance × 0.3", {"disturbance": {c: {"sine_mNm": 0.3, "pulse_mNm": 0.3} for c in "xyz"}}),
)


@dataclass
class Designs:
    hinf: pm.InnerDesign
    mixed: pm.InnerDesign
    nlpid_gains: tuple[float, float, float]
    nlpid_train_rms_deg: float
    seconds: float

    def summary(self) -> dict:
        out = {}
        for d in (self.hinf, self.mixed):
            s = d.design.summary()
            out[d.kind] = {"gamma_opt": d.gamma_opt, "gamma_actual": s["gamma_actual"], "h2_actual": s["h2_actual"],
                           "controller_order": s["controller_order"], "max_pole_abs": s["max_pole_abs"]}
        out["nlpid"] = {"kp": self.nlpid_gains[0], "ki": self.nlpid_gains[1], "kd": self.nlpid_gains[2],
                        "train_tracking_rms_deg": self.nlpid_train_rms_deg}
        out["design_seconds"] = self.seconds
        return out


def scaled(case: dict, overrides: dict) -> dict:
    """The case with numbers multiplied by the overrides (nested dicts of factors)."""
    def mul(d: dict, o: dict) -> dict:
        return {k: (mul(v, o[k]) if isinstance(v, dict) else v * o[k]) if k in o else v for k, v in d.items()}
    return case_from_dict(mul(case, overrides), "<sensitivity>")


def _training_case(case: dict) -> dict:
    p = case["pid"]
    d = {c: {**case["disturbance"][c], "sine_hz": case["disturbance"][c]["sine_hz"] * p["train_freq_scale"]} for c in "xyz"}
    return case_from_dict({**case, "disturbance": {**case["disturbance"], **d, "pulse_at_s": p["train_pulse_at_s"]}}, "<training>")


def tune_nlpid(case: dict) -> tuple[tuple[float, float, float], float]:
    """NLPID gains for the best tracking on the training case (nominal plant, the trajectory, a
    disturbance of Table 1's class but not its realization): a coarse grid, then Nelder–Mead in log
    gains, `pid.budget` simulations in all — as the rig's PID is tuned (gspd tune --pid)."""
    p = pm.params(case)
    plant = sim.discrete_plant(p, 1.0 / case["run"]["rate_hz"])
    sig = sim.signals(_training_case(case))
    limit = case["run"]["torque_limit_mNm"] * pm.MNM
    us = case["design"]["torque_scale_mNm"] * pm.MNM
    # the grid spans crossover around the platform's torque-to-rate gain H/(J·K'), K' = K + H²/J
    g0 = us * p.H / (p.J * (p.K + p.H ** 2 / p.J))
    budget = case["pid"]["budget"]
    spent = 0

    pid_fields = CONFIG.fields["pid"].fields
    top = np.log([pid_fields[k].hi for k in ("kp", "ki", "kd")])  # the baseline's own gain ranges

    def cost(lg: np.ndarray) -> float:
        nonlocal spent
        spent += 1
        if np.any(lg > top):
            return 1e3
        run = sim.simulate("nlpid", plant, sig, pc.NLPID(case, tuple(np.exp(lg)), pm.pairing(p)), limit=limit,
                           settle_s=case["run"]["settle_s"])
        v = run.tracking_rms_deg
        return v if math.isfinite(v) else 1e3

    grid = [np.log([kp / g0, ki / g0, kd / g0]) for kp in (1.4, 4.5, 14.0, 45.0) for ki in (0.45, 4.5, 45.0)
            for kd in (0.045, 0.14, 0.45, 1.4)]  # loop gains (rad/s per rad, 1/s², 1) over ~1.5 decades
    scores = [cost(g) for g in grid]
    x0 = grid[int(np.argmin(scores))]
    res = scipy.optimize.minimize(cost, x0, method="Nelder-Mead",
                                  options={"maxfev": max(1, budget - spent), "xatol": 0.02, "fatol": 1e-4})
    best = res.x if res.fun <= min(scores) else x0
    return tuple(float(v) for v in np.exp(best)), float(min(res.fun, min(scores)))


def design_all(case: dict) -> Designs:
    t0 = time.perf_counter()
    hinf = pm.design_inner(case, "hinf")
    mixed = pm.design_inner(case, "mixed", gamma_opt=hinf.gamma_opt)
    p = pm.params(case)
    plant = sim.discrete_plant(p, 1.0 / case["run"]["rate_hz"])
    for d in (hinf, mixed):
        A, _, _ = pc.closed_loop(plant, pc.assemble(d), case["design"]["torque_scale_mNm"] * pm.MNM)
        rho = pc.spectral_radius(A, p)
        if rho >= 1.0:
            raise SynthesisError(
                f"the {d.kind} inner loop, designed per channel, is unstable on the coupled platform (spectral radius "
                f"{rho:.4g}): raise design.w_effort (the weight on torque) or lower design.pole_radius_hz")
    gains, train = tune_nlpid(case)
    return Designs(hinf, mixed, gains, train, time.perf_counter() - t0)


def _controller(name: str, case: dict, designs: Designs, plant_nominal: sim.DiscretePlant, sig: sim.Signals):
    if name == "nlpid":
        return pc.NLPID(case, designs.nlpid_gains, pm.pairing(pm.params(case)))
    outer, inner = name.split("/")
    d = designs.hinf if inner == "hinf" else designs.mixed
    return pc.DoubleLoop(case, plant_nominal, d, sig.r, sig.rdot, id_terms=outer == "idmpc")


def run_case(case: dict, designs: Designs, *, uncertain: bool, disturbance: bool = True) -> tuple[dict, dict]:
    """Every configuration on the Table 1 case (nominal plant) or the Fig. 9 case (uncertain plant);
    without `disturbance`, the trajectory alone."""
    dt = 1.0 / case["run"]["rate_hz"]
    nominal = sim.discrete_plant(pm.params(case), dt)
    plant = sim.discrete_plant(pm.params(case, uncertain), dt) if uncertain else nominal
    sig = sim.signals(case, disturbance=disturbance)
    quiet = sim.Signals(sig.t, 0 * sig.r, 0 * sig.r, 0 * sig.Td, sig.noise)
    limit, settle = case["run"]["torque_limit_mNm"] * pm.MNM, case["run"]["settle_s"]
    rows, runs = {}, {}
    for name in CONFIGURATIONS:
        run = sim.simulate(name, plant, sig, _controller(name, case, designs, nominal, sig), limit=limit, settle_s=settle)
        noise = sim.simulate(name, plant, quiet, _controller(name, case, designs, nominal, quiet), limit=limit, settle_s=settle)
        rows[name] = {**run.metrics(), "noise_effort_rms_mNm": noise.effort_rms_mNm}
        runs[name] = run
    base = rows["nlpid"]["effort_rms_mNm"]
    for r in rows.values():
        r["improvement_pct"] = 100.0 * (base - r["effort_rms_mNm"]) / base  # Table 1's last column
    return rows, runs


def claims(table1: dict, fig9: dict, trajectory: dict | None = None) -> list[dict]:
    """The paper's orderings, each with whether it holds here and the numbers behind it (and, with the
    trajectory-only case, what the ID terms do without a disturbance: not a claim of the paper's)."""
    e = {k: v["effort_rms_mNm"] for k, v in table1.items()}
    t9 = {k: v["tracking_rms_deg"] for k, v in fig9.items()}
    order = sorted(CONFIGURATIONS, key=lambda k: e[k])
    out = [
        {"claim": "every double loop uses less control moment than NLPID (Table 1)",
         "holds": all(e[k] < e["nlpid"] for k in CONFIGURATIONS[1:]),
         "detail": ", ".join(f"{k} {e[k]:.3g}" for k in CONFIGURATIONS) + " mN·m"},
        {"claim": "mixed H2/H∞ uses less control moment than pure H∞ (Table 1)",
         "holds": e["mpc/mixed"] < e["mpc/hinf"] and e["idmpc/mixed"] < e["idmpc/hinf"],
         "detail": f"MPC {e['mpc/mixed']:.4g} vs {e['mpc/hinf']:.4g}, ID-MPC {e['idmpc/mixed']:.4g} vs {e['idmpc/hinf']:.4g} mN·m; "
                   f"noise-driven part {table1['mpc/mixed']['noise_effort_rms_mNm']:.3g} vs {table1['mpc/hinf']['noise_effort_rms_mNm']:.3g}"},
        {"claim": "the five rows in Table 1's order of control moment",
         "holds": tuple(order) == PAPER_ORDER, "detail": " < ".join(order)},
        {"claim": "the ID terms buy tracking under disturbance and uncertainty (Fig. 9)",
         "holds": t9["idmpc/hinf"] < t9["mpc/hinf"] and t9["idmpc/mixed"] < t9["mpc/mixed"],
         "detail": f"H∞ {t9['idmpc/hinf']:.3g}° vs {t9['mpc/hinf']:.3g}°, mixed {t9['idmpc/mixed']:.3g}° vs {t9['mpc/mixed']:.3g}° tracking RMS"},
        {"claim": "... for a little more control moment (Table 1: ID rows above their MPC rows, by < 10 %)",
         "holds": all(e[f"mpc/{i}"] < e[f"idmpc/{i}"] < 1.1 * e[f"mpc/{i}"] for i in ("hinf", "mixed")),
         "detail": ", ".join(f"{i}: {100 * (e[f'idmpc/{i}'] / e[f'mpc/{i}'] - 1):+.1f} %" for i in ("hinf", "mixed"))},
    ]
    if trajectory is not None:
        tt = {k: v["tracking_rms_deg"] for k, v in trajectory.items()}
        out.append({"claim": "(not the paper's) the ID terms buy tracking of the trajectory alone (nominal, no disturbance)",
                    "holds": tt["idmpc/hinf"] < tt["mpc/hinf"] and tt["idmpc/mixed"] < tt["mpc/mixed"],
                    "detail": f"H∞ {tt['idmpc/hinf']:.3g}° vs {tt['mpc/hinf']:.3g}°, mixed {tt['idmpc/mixed']:.3g}° vs "
                              f"{tt['mpc/mixed']:.3g}° tracking RMS"})
    return out


def paper(case: dict, *, sensitivity: bool = True, log: Callable[[str], None] = lambda s: None) -> tuple[dict, dict]:
    log(f"designing on the paper's model ({case['name']}): H∞ and mixed H2/H∞ inner loops, NLPID gains")
    designs = design_all(case)
    log(f"  done in {designs.seconds:.1f} s; running the Table 1 case and the Fig. 9 case")
    table1, runs1 = run_case(case, designs, uncertain=False)
    fig9, runs9 = run_case(case, designs, uncertain=True)
    trajectory, _ = run_case(case, designs, uncertain=False, disturbance=False)
    result = {"case": case, "designs": designs.summary(), "table1": table1, "fig9": fig9, "trajectory": trajectory,
              "claims": claims(table1, fig9, trajectory), "paper_table1": PAPER_TABLE1, "sensitivity": []}
    if sensitivity:
        for label, over in SENSITIVITY:
            log(f"  sensitivity: {label}")
            c, d, err, factor = None, None, "", 1.0
            for factor in (1.0, 4.0, 16.0):  # a loop the coupling destabilizes: a heavier H∞ torque weight
                c = scaled(case, {**over, "design": {**over.get("design", {}), "w_effort": factor}})
                try:
                    d = design_all(c)
                    break
                except SynthesisError as exc:
                    err = str(exc)
            if d is None:
                result["sensitivity"].append({"change": label, "error": err})
                continue
            t1, _ = run_case(c, d, uncertain=False)
            f9, _ = run_case(c, d, uncertain=True)
            result["sensitivity"].append({"change": label, "w_effort_factor": factor,
                                          "claims": [k["holds"] for k in claims(t1, f9)],
                                          "effort_rms_mNm": {k: v["effort_rms_mNm"] for k, v in t1.items()},
                                          "tracking_rms_deg": {k: v["tracking_rms_deg"] for k, v in t1.items()}})
    return result, {"table1": runs1, "fig9": runs9}


def report(result: dict) -> str:
    lines = []
    for key, title in (("table1", "Table 1 case (nominal platform, known disturbance)"),
                       ("fig9", "Fig. 9 case (disturbance and parameter uncertainty)"),
                       ("trajectory", "The trajectory alone (nominal platform, no disturbance)")):
        lines += [title,
                  f"  {'configuration':13s} {'moment RMS':>11s} {'paper':>6s} {'improve':>8s} {'noise part':>10s} "
                  f"{'rate RMS':>9s} {'track RMS':>9s} {'track max':>9s}",
                  f"  {'':13s} {'(mN·m)':>11s} {'':>6s} {'(%)':>8s} {'(mN·m)':>10s} {'(mN·m/s)':>9s} {'(deg)':>9s} {'(deg)':>9s}"]
        for k in CONFIGURATIONS:
            r = result[key][k]
            paper_v = f"{PAPER_TABLE1[k]:6.2f}" if key == "table1" else f"{'':6s}"
            lines.append(f"  {k:13s} {r['effort_rms_mNm']:11.3f} {paper_v} {r['improvement_pct']:8.1f} "
                         f"{r['noise_effort_rms_mNm']:10.3f} {r['effort_rate_rms_mNm_s']:9.1f} {r['tracking_rms_deg']:9.3f} "
                         f"{r['tracking_max_deg']:9.2f}")
        lines.append("")
    lines.append("The paper's claims on this model (improve: (NLPID − row) / NLPID, Table 1's last column):")
    for c in result["claims"]:
        lines.append(f"  [{'holds' if c['holds'] else 'fails'}] {c['claim']}: {c['detail']}")
    if result["sensitivity"]:
        lines += ["", "Sensitivity (one change at a time; claims in the order above: + holds, - fails):"]
        for s in result["sensitivity"]:
            if "error" in s:
                lines.append(f"  {s['change']:26s} design failed: {s['error']}")
                continue
            marks = "".join("+" if h else "-" for h in s["claims"])
            e = s["effort_rms_mNm"]
            w = f" (design.w_effort × {s['w_effort_factor']:g})" if s["w_effort_factor"] != 1 else ""
            lines.append(f"  {s['change']:26s} {marks}  moment " + ", ".join(f"{k} {e[k]:.3g}" for k in CONFIGURATIONS) + w)
    return "\n".join(lines)


def plot(runs: dict, path: Path) -> Path:
    """Tracking error and control moment per output, both cases, every configuration."""
    from ..plots import _plt, _save

    plt = _plt()
    fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharex=True)
    for j, (key, title) in enumerate((("table1", "Table 1 case"), ("fig9", "Fig. 9 case (uncertain platform)"))):
        for name, r in runs[key].items():
            axes[0, j].plot(r.t, np.degrees(r.s[:, 0] - r.r[:, 0]), lw=0.8, label=name)
            axes[1, j].plot(r.t, np.degrees(np.sqrt(np.mean((r.s - r.r) ** 2, axis=1))), lw=0.8, label=name)
            axes[2, j].plot(r.t, np.sqrt(np.mean(r.U ** 2, axis=1)) / pm.MNM, lw=0.8, label=name)
        axes[0, j].set_title(title)
        axes[0, j].set_ylabel("s_x error (deg)")
        axes[1, j].set_ylabel("RMS error over axes (deg)")
        axes[2, j].set_ylabel("control moment RMS over axes (mN·m)")
        axes[2, j].set_xlabel("t (s)")
        for ax in axes[:, j]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    for ax in axes[:2].ravel():
        ax.set_ylim(-5, 5) if ax in axes[0] else ax.set_ylim(0, 5)
    return _save(fig, path)


def main(args) -> int:
    from ..cli import out_file
    from .params import load_case

    case = load_case(args.model)
    json_out = out_file(args.json, "--json") if args.json else None
    plot_out = out_file(args.plot, "--plot") if args.plot else None
    result, runs = paper(case, sensitivity=not args.no_sensitivity, log=lambda s: print(s, flush=True))
    print(report(result))
    if json_out:
        from ..design.artifact import _clean

        json_out.write_text(json.dumps(_clean(result), indent=1))
        print(f"wrote {json_out}")
    if plot_out:
        print(f"wrote {plot(runs, plot_out)}")
    return 0
