"""``encbilat plot``: the seed's figure set from a trial CSV.

Writes one PNG per figure of the seed (§V): angles θ_l/θ_f per axis, the angle error
θ_l − θ_f per axis, the reaction-torque estimates τ̂_e,l/τ̂_e,f per axis, the
computation time per step, and the quantization error δ per axis.

Example::

    $ encbilat trial --scenario free-motion --group safe-128 --out run.csv
    $ encbilat plot run.csv --out figures/
    figures/angles_yaw.png ...
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from encbilat.errors import ConfigError

__all__ = ["FIGURES", "load_csv", "main", "plot_figures"]

REQUIRED = (
    "t", "theta_l_yaw", "theta_f_yaw", "theta_l_pitch", "theta_f_pitch",
    "tau_l_yaw", "tau_f_yaw", "tau_l_pitch", "tau_f_pitch",
    "delta_l_yaw", "delta_f_yaw", "delta_l_pitch", "delta_f_pitch",
    "compute_ms_l", "compute_ms_f",
)

# file stem -> title (what each PNG shows)
FIGURES = {
    "angles_yaw": "Rotation angles θ_l, θ_f — yaw",
    "angles_pitch": "Rotation angles θ_l, θ_f — pitch",
    "error_yaw": "Angle error θ_l − θ_f — yaw",
    "error_pitch": "Angle error θ_l − θ_f — pitch",
    "torque_yaw": "Reaction-torque estimates τ̂_e,l, τ̂_e,f — yaw",
    "torque_pitch": "Reaction-torque estimates τ̂_e,l, τ̂_e,f — pitch",
    "compute_time": "Controller computation time per step",
    "quantization_yaw": "Quantization error δ of the current — yaw",
    "quantization_pitch": "Quantization error δ of the current — pitch",
}

LEADER = "tab:red"  # the seed's colours: red leader, blue follower
FOLLOWER = "tab:blue"


def load_csv(path: Path) -> dict[str, np.ndarray]:
    """Read a trial CSV (header row, one row per step) into column arrays.

    Raises:
        ConfigError: unreadable file, no header, missing columns, no data rows or
            non-numeric values (the message names the file and what to do).
    """
    import warnings

    try:
        with open(path, encoding="utf-8") as fh:
            header = [h.strip() for h in fh.readline().strip().split(",")]
            has_rows = any(line.strip() for line in fh)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path} is not a text CSV ({exc.reason}); expected a trial CSV "
                          "written by 'encbilat trial --out FILE.csv'") from exc
    missing = [c for c in REQUIRED if c not in header]
    if missing:
        raise ConfigError(f"{path} lacks columns {missing}; write it with "
                          "'encbilat trial --out FILE.csv'")
    if not has_rows:
        raise ConfigError(f"{path} has a header but no data rows; expected one row per step")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    except OSError as exc:
        raise ConfigError(f"cannot read {path}: {exc.strerror}") from exc
    except ValueError as exc:
        raise ConfigError(f"{path} is not a numeric trial CSV: {exc}") from exc
    if data.shape[1] != len(header):
        raise ConfigError(f"{path}: {len(header)} header columns but {data.shape[1]} values "
                          "per row")
    return {name: data[:, i] for i, name in enumerate(header)}


def plot_figures(columns: dict[str, np.ndarray], out_dir: Path) -> list[Path]:
    """Write the figure set as PNGs into ``out_dir``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    t = columns["t"]
    deg = np.degrees
    written: list[Path] = []

    def save(fig: object, stem: str) -> None:
        path = out_dir / f"{stem}.png"
        fig.savefig(path, dpi=110)  # type: ignore[attr-defined]
        plt.close(fig)  # type: ignore[arg-type]
        written.append(path)

    for axis in ("yaw", "pitch"):
        fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
        ax.plot(t, deg(columns[f"theta_l_{axis}"]), color=LEADER, label="θ_l (leader)")
        ax.plot(t, deg(columns[f"theta_f_{axis}"]), color=FOLLOWER, ls="--",
                label="θ_f (follower)")
        ax.set(xlabel="time [s]", ylabel="angle [deg]", title=FIGURES[f"angles_{axis}"])
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
        save(fig, f"angles_{axis}")

        fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
        err = deg(columns[f"theta_l_{axis}"] - columns[f"theta_f_{axis}"])
        ax.plot(t, err, color="black")
        ax.set(xlabel="time [s]", ylabel="θ_l − θ_f [deg]", title=FIGURES[f"error_{axis}"])
        ax.grid(alpha=0.3)
        save(fig, f"error_{axis}")

        fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
        ax.plot(t, columns[f"tau_l_{axis}"], color=LEADER, label="τ̂_e,l (leader)")
        ax.plot(t, columns[f"tau_f_{axis}"], color=FOLLOWER, label="τ̂_e,f (follower)")
        ax.set(xlabel="time [s]", ylabel="torque [Nm]", title=FIGURES[f"torque_{axis}"])
        ax.legend(loc="best")
        ax.grid(alpha=0.3)
        save(fig, f"torque_{axis}")

        fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
        for side, color in (("l", LEADER), ("f", FOLLOWER)):
            d = columns[f"delta_{side}_{axis}"]
            if np.all(np.isnan(d)):
                continue
            ax.plot(t, d, color=color, label=f"δ_{side}")
        ax.set(xlabel="time [s]", ylabel="δ [A]", title=FIGURES[f"quantization_{axis}"])
        ax.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best")
        else:
            ax.text(0.5, 0.5, "plaintext run: no quantization error", ha="center",
                    transform=ax.transAxes)
        ax.grid(alpha=0.3)
        save(fig, f"quantization_{axis}")

    fig, ax = plt.subplots(figsize=(7, 3.2), layout="constrained")
    ax.plot(t, columns["compute_ms_l"], color=LEADER, lw=0.8, label="leader")
    ax.plot(t, columns["compute_ms_f"], color=FOLLOWER, lw=0.8, label="follower")
    ax.set(xlabel="time [s]", ylabel="computation time [ms]", title=FIGURES["compute_time"])
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    save(fig, "compute_time")
    return written


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``encbilat plot``; returns the exit code."""
    p = argparse.ArgumentParser(prog="encbilat plot",
                                description="Draw the seed's figure set from a trial CSV.")
    p.add_argument("csv", type=Path, help="trial CSV written by 'encbilat trial --out'")
    p.add_argument("--out", type=Path, required=True, help="directory for the PNG files")
    args = p.parse_args(argv)
    for path in plot_figures(load_csv(args.csv), args.out):
        print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
