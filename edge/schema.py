"""The base of every configuration schema (edge's core: no I/O, no runtime).

Config models of the runtime, the drivers, the plant and the neural controller all
derive from ``StrictModel``, so an unknown key anywhere is an error with its key path
and line, never silently ignored.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StrictModel(BaseModel):
    """Base for config models: unknown keys are errors, not silently ignored."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class NoOptions(StrictModel):
    """A driver (or part) without options."""
