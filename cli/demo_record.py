"""What a demo folder holds: ``demo-plan.json``, the settings of each step of the plan the
demo ran there and the steps that finished, so that a rerun keeps what matches its plan."""

from __future__ import annotations

import json
from pathlib import Path

PLAN_FILE = "demo-plan.json"
# Each step's inputs that other steps make: a step redone makes those after it stale.
NEEDS = {"pack": ("indoor", "outdoor"), "train": ("pack",), "eval": ("train",)}


class DemoRecord:
    """The plan of a demo in ``folder`` (step -> its settings) against the one recorded
    there by an earlier demo, if any; written at once, and again as each step finishes."""

    def __init__(self, folder: Path, plan: dict[str, list[str]]):
        self.path = folder / PLAN_FILE
        before = json.loads(self.path.read_text()) if self.path.is_file() else None
        # No record: the folder is not (yet) a demo's, so nothing in it is the demo's to replace.
        self.owned = before is not None
        self.before = before["steps"] if before else {}
        self.finished_before = set(before["done"]) if before else set()
        self.plan = plan
        self.done: list[str] = []
        self.redone: set[str] = set()
        self._write()

    def matches(self, step: str) -> bool:
        """``step``'s settings are the recorded ones and nothing it reads was made anew."""
        return (self.owned and self.before.get(step) == self.plan[step]
                and not any(n in self.redone for n in NEEDS.get(step, ())))

    def reusable(self, step: str) -> bool:
        """``step`` finished before as planned now: its output can stay."""
        return self.matches(step) and step in self.finished_before

    def finish(self, step: str, redone: bool) -> None:
        self.done.append(step)
        if redone:
            self.redone.add(step)
        self._write()

    def _write(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        # Steps that finished before and still match count as done until redone.
        done = sorted(set(self.done) | {s for s in self.finished_before if self.reusable(s)})
        tmp.write_text(json.dumps({"steps": self.plan, "done": done}, indent=2) + "\n")
        tmp.replace(self.path)
