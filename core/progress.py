"""Long engine steps (fit, refit, extract, register, train) are generators: they yield Progress
between iterations and return their result (StopIteration.value). Stopping the iteration cancels
the step; a step never modifies its inputs, so a cancelled step leaves nothing changed."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Generator, TypeVar

Result = TypeVar("Result")
Steps = Generator["Progress", None, Result]


@dataclass(frozen=True)
class Progress:
    step: int
    total: int
    message: str = ""
    values: dict[str, float] = field(default_factory=dict)  # e.g. current losses

    @property
    def fraction(self) -> float:
        return min(1.0, self.step / self.total) if self.total > 0 else 0.0

    def __str__(self) -> str:
        losses = " ".join(f"{k}={v:.4g}" for k, v in self.values.items())
        return f"[{self.step}/{self.total}] {self.message} {losses}".rstrip()


def run_steps(steps: Steps[Result], report: Callable[[Progress], None] | None = None) -> Result:
    """Drive a step generator to its end, passing each Progress to `report`; return its result."""
    while True:
        try:
            progress = next(steps)
        except StopIteration as stop:
            return stop.value
        if report is not None:
            report(progress)


def relabelled(steps: Steps[Result], relabel: Callable[[Progress], Progress]) -> Steps[Result]:
    """`steps` with each Progress passed through `relabel` (e.g. counted against a caller's
    total), and the same result: for a sub-step whose own counting would make a bar go back."""
    while True:
        try:
            progress = next(steps)
        except StopIteration as stop:
            return stop.value
        yield relabel(progress)
