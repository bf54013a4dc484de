"""``encbilat ident``: identify the arm's nonlinear terms f(θ, ω) and save the model.

Runs the seed's static and constant-velocity tests on every joint of a simulated arm
preset (``--arm``, default the seed's yaw/pitch arm; :func:`encbilat.trial.ident.identify`),
fits each joint's form (by its f-model family), prints the coefficients with their fit
residuals and writes the model as JSON, one entry per joint, which a trial on that arm
then uses as f̂ (``encbilat trial --f-model model.json``; the lab server stores it as a
plant model).

Example::

    $ encbilat ident --out model.json --plot figures/
    yaw    cable_friction  a_c=0.0619 b_c=0.0107 ...   residuals: static_rms_nm=1.76e-04 ...
    $ encbilat ident --arm three-joint --out model3.json   # yaw, shoulder, elbow
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from encbilat.plant.presets import arm_names, get_arm
from encbilat.trial.fhat import save_f_models
from encbilat.trial.ident import identify

__all__ = ["main", "plot_identification"]


def plot_identification(result: Any, out_dir: Path) -> list[Path]:
    """Fitted curves over the measured points: static and velocity test per joint
    (``ident_<joint>.png``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for axis, model in result.models.items():
        st, ve = result.static[axis], result.velocity[axis]
        fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
        th = np.asarray(st["theta"])
        a1.plot(np.degrees(th), st["tau_d"], "o", color="black", ms=4, label="measured τ̂_d")
        grid = np.linspace(th.min(), th.max(), 200)
        c = model.to_dict()
        if "a_g" in c:  # gravity: a_g sin(b_g θ + c_g)
            static_fit = c["a_g"] * np.sin(c["b_g"] * grid + c["c_g"])
        else:  # cable spring: a_c θ + b_c
            static_fit = c["a_c"] * grid + c["b_c"]
        a1.plot(np.degrees(grid), static_fit, color="tab:red", label="fitted static part")
        a1.set(xlabel="θ [deg]", ylabel="torque [Nm]", title=f"{axis}: static test")
        a1.legend()
        a1.grid(alpha=0.3)
        # Friction alone: the measured torque minus the fitted static part, against the
        # fitted f(θ, ω) − f(θ, 0) (which does not depend on θ for the seed's forms).
        w = np.asarray(ve["omega_f"])
        th_v = np.asarray(ve["theta_f"])
        static_part = np.array([model(float(t), 0.0) for t in th_v])
        a2.plot(w, np.asarray(ve["tau_d"]) - static_part, ".", color="black", ms=3,
                label="measured τ̂_d − f(θ, 0)")
        wg = np.linspace(w.min(), w.max(), 400)
        a2.plot(wg, [model(0.0, float(v)) - model(0.0, 0.0) for v in wg], color="tab:red",
                label="fit friction")
        a2.set(xlabel="ω [rad/s]", ylabel="friction torque [Nm]",
               title=f"{axis}: constant-velocity test")
        a2.legend()
        a2.grid(alpha=0.3)
        path = out_dir / f"ident_{axis}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat ident``; returns the exit code."""

    p = argparse.ArgumentParser(prog="encbilat ident", description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, help="write the fitted model (JSON) here")
    p.add_argument("--plot", type=Path, metavar="DIR", help="write fit figures (PNG) here")
    p.add_argument("--json", action="store_true", help="print coefficients and residuals as JSON")
    p.add_argument("--arm", choices=arm_names(), default="seed",
                   help="arm preset to identify (its joints; default: seed)")
    args = p.parse_args(argv)
    result = identify(get_arm(args.arm))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        save_f_models(result.models, args.out)
    if args.plot is not None:
        plot_identification(result, args.plot)
    summary = result.to_dict()
    if args.json:
        print(json.dumps(summary, sort_keys=True))
    else:
        width = max(6, *(len(a) for a in summary["models"]))  # the joint names line up
        for axis, model in summary["models"].items():
            coeffs = " ".join(f"{k}={v:.6g}" for k, v in model.items()
                              if isinstance(v, int | float))
            res = summary["residuals"][axis]
            res_txt = " ".join(f"{k}={v:.2e}" for k, v in res.items())
            print(f"{axis:{width}s} {model.get('form', '')}  {coeffs}   residuals: {res_txt}")
        if args.out is not None:
            print(f"model written to {args.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
