"""Config section of perception ([perception]): imaging, stereo, tracking, registration."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class PerceptionSettings(_Section):
    """Perception settings; subsections are added by the modules that use them."""
