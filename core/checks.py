"""Range checks of option dataclasses (FitOptions, RefitOptions, ExtractOptions)."""
from __future__ import annotations


def refuse_out_of_range(options, checks: dict[str, bool], rule: str) -> None:
    """A ValueError naming the options' fields whose check failed, with the rule they break."""
    bad = [f"{name}={getattr(options, name)!r}" for name, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{type(options).__name__} out of range: {', '.join(bad)} ({rule})")
