"""Print the README's fault table: every built-in fault set against I-DOBC in lockstep, measured afresh.

    python tools/fault_table.py          # ~1 min on 2 cores

The thesis scenario, seed 0, at the abstract level each set is tested at in ``tests/test_faults.py``
(25 % for ``loss10``, 0 % for ``sensor-stop`` and the floods, 10 % otherwise); one markdown row per set.
"""

from __future__ import annotations

import sys

from plant_emulator.faults import FAULT_SETS
from tcc_tools.runner import RunSpec, run_closed_loop

LEVEL = {"loss10": 25.0, "sensor-stop": 0.0, "flood-zero": 0.0, "flood-random": 0.0}


def row(name: str) -> str:
    m = run_closed_loop(RunSpec(controller="idobc", level_pct=LEVEL.get(name, 10.0), seed=0, faults=name)).metrics
    injected = sum(m.get("injected_faults", {}).values())
    rejected = ", ".join(f"{n} {k}" for k, n in sorted(m["rejected_frames"].items())) or "none"
    reaction = m.get("failsafe_reaction_ms")
    react = f"{reaction:.0f} ms" if isinstance(reaction, float) and reaction == reaction else "-"
    return (
        f"| `{name}` | {FAULT_SETS[name].description} | {LEVEL.get(name, 10.0):g} % | {injected} | {rejected} "
        f"| {m['implausible_samples']} | {m['failsafe_entries']} | {react} | {m['lockup_events']} "
        f"| {m['tracking_rms_rpm']:.2f} |"
    )


def main() -> int:
    print(
        "| fault set | what | level | injected | rejected frames by class | implausible samples held "
        "| fail-safe entries | fault onset to 0 kPa | lock-ups | tracking RMS RPM |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in FAULT_SETS:
        print(row(name), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
