"""Progress printers for the commands: ``progress(fraction, message)`` callbacks (pipeline.progress)."""

from __future__ import annotations

import typer


def bar_progress(bar):
    """A callback driving a typer progress bar of 1000 steps."""
    state = {"done": 0}

    def report(fraction: float, message: str) -> None:
        step = int(min(max(fraction, 0.0), 1.0) * 1000) - state["done"]
        if step > 0:
            bar.update(step)
            state["done"] += step

    return report


def step_progress():
    """A callback that prints each step once to stderr: the message up to its first colon
    ("stage 2 (all joints)", "cutting the skirt out"), whenever it changes."""
    last = {"step": None}

    def report(fraction: float, message: str) -> None:
        step = message.split(":")[0]
        if step != last["step"]:
            last["step"] = step
            typer.echo(f"  {step}", err=True)

    return report
