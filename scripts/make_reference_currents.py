"""Reference currents for the seed scenarios, written before the one-`Side` refactor.

Runs every teleoperation preset of :data:`encbilat.trial.scenario.SCENARIOS` lock-step
(plaintext, plus encrypted for one scenario) and writes, per step, each side's applied
and commanded currents for every joint with 17 significant digits to
``tests/data/reference/<case>.csv.gz``. ``tests/test_reference_currents.py`` re-runs the same
cases and asserts every value within 1e-12 A, so a refactor of the period step cannot
change what the seed's 2-joint arm does.

Encrypted runs are reproducible although keys and randomizers are fresh: decryption
recovers the encoded integers exactly, so the decoded currents depend only on γ and the
signals (the overflow check guarantees no wrap-around).

Usage: ``python scripts/make_reference_currents.py [--check]`` (``--check`` compares
instead of writing; exit 1 on a mismatch).
"""

from __future__ import annotations

import argparse
import csv
import gzip
import io
import json
import sys
from pathlib import Path

from encbilat.trial import TrialConfig, run_trial

REF_DIR = Path(__file__).resolve().parent.parent / "tests" / "data" / "reference"
#: Applied (after saturation) and commanded (before) current columns of a node record.
CURRENT_COLUMNS = ("i_yaw", "i_pitch", "i_cmd_yaw", "i_cmd_pitch")
SIDES = ("leader", "follower")
#: case name -> TrialConfig keyword arguments. Durations cover each preset's events
#: (contact presets: approach, push, hold and release); the interactive preset has no
#: operator input here, so a few seconds of holding against the hand suffice.
CASES: dict[str, dict[str, object]] = {
    "free-motion_plain": {"scenario": "free-motion", "mode": "plain"},
    "hard-contact_plain": {"scenario": "hard-contact", "mode": "plain"},
    "soft-contact_plain": {"scenario": "soft-contact", "mode": "plain"},
    "interactive_plain": {"scenario": "interactive", "mode": "plain", "duration_s": 3.0},
    "free-motion_tremor_plain": {
        "scenario": "free-motion",
        "mode": "plain",
        "duration_s": 4.0,
        "seed": 7,
        "overrides": {"hand_noise_nm": 0.01},
    },
    # pushes hard enough that both sides saturate in yaw (applied != commanded current)
    "hard-contact_saturating_plain": {
        "scenario": "hard-contact",
        "mode": "plain",
        "duration_s": 6.0,
        "overrides": {"push_torque_nm": 1.5},
    },
    "hard-contact_ffdhe2048": {
        "scenario": "hard-contact",
        "mode": "encrypted",
        "group": "ffdhe2048",
        "duration_s": 4.0,
    },
}


def header() -> list[str]:
    """The CSV header: step, then side_column for every side and current column."""
    return ["step"] + [f"{s}_{c}" for s in SIDES for c in CURRENT_COLUMNS]


def run_case(name: str) -> tuple[list[list[float]], list[dict[str, object]]]:
    """Run one case: rows [step, leader currents..., follower currents...] and the events.

    Events drop ``wall_s`` (machine time); the rest (contact, saturation, ...) is
    deterministic.
    """
    res = run_trial(TrialConfig(**CASES[name]))  # type: ignore[arg-type]
    nodes = res.nodes
    steps = nodes["leader"]["step"]
    cols = [nodes[s][c] for s in SIDES for c in CURRENT_COLUMNS]
    rows = [[float(steps[i])] + [float(col[i]) for col in cols] for i in range(len(steps))]
    events = [{k: v for k, v in e.items() if k != "wall_s"} for e in res.events]
    return rows, json.loads(json.dumps(events))


def write_case(name: str, rows: list[list[float]]) -> Path:
    """Write one case's rows with 17 significant digits (round-trips a float64), gzipped."""
    REF_DIR.mkdir(parents=True, exist_ok=True)
    path = REF_DIR / f"{name}.csv.gz"
    # mtime=0: regenerating identical data gives identical bytes (no spurious git diff)
    with gzip.GzipFile(path, "wb", mtime=0) as gz, io.TextIOWrapper(gz, newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header())
        for r in rows:
            w.writerow([str(int(r[0]))] + [format(v, ".17g") for v in r[1:]])
    return path


def write_events(name: str, events: list[dict[str, object]]) -> Path:
    """Write one case's event list as JSON."""
    path = REF_DIR / f"{name}.events.json"
    path.write_text(json.dumps(events, indent=1) + "\n")
    return path


def read_events(name: str) -> list[dict[str, object]]:
    """The committed event list of one case."""
    return json.loads((REF_DIR / f"{name}.events.json").read_text())  # type: ignore[no-any-return]


def read_case(name: str) -> list[list[float]]:
    """Read one committed reference CSV back as float rows (header checked)."""
    path = REF_DIR / f"{name}.csv.gz"
    with gzip.open(path, "rt", newline="") as f:
        rd = csv.reader(f)
        head = next(rd)
        if head != header():
            raise ValueError(f"{path}: header {head} differs from {header()}")
        return [[float(v) for v in row] for row in rd]


def compare(ref: list[list[float]], got: list[list[float]], tol: float = 1e-12) -> list[str]:
    """Differences beyond ``tol`` (at most 10 described); empty when they agree."""
    if len(ref) != len(got):
        return [f"step count {len(got)} != reference {len(ref)}"]
    bad: list[str] = []
    names = header()
    for r, g in zip(ref, got):
        for j, (a, b) in enumerate(zip(r, g)):
            if not abs(a - b) <= tol:  # NaN-safe: NaN fails
                bad.append(f"step {int(r[0])} {names[j]}: ref {a!r} got {b!r}")
                if len(bad) >= 10:
                    return bad
    return bad


def main(argv: list[str] | None = None) -> int:
    """Write (or with --check compare) every case."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare instead of writing")
    ap.add_argument("cases", nargs="*", help="case names (default all)")
    args = ap.parse_args(argv)
    status = 0
    for name in args.cases or list(CASES):
        rows, events = run_case(name)
        if args.check:
            bad = compare(read_case(name), rows)
            if events != read_events(name):
                bad.append("events differ from the reference")
            print(f"{name}: {'OK' if not bad else 'MISMATCH'} ({len(rows)} steps)")
            for b in bad:
                print("  " + b)
            status |= bool(bad)
        else:
            write_events(name, events)
            print(f"{name}: wrote {write_case(name, rows)} ({len(rows)} steps)")
    return status


if __name__ == "__main__":
    sys.exit(main())
