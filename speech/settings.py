"""Config section of the speech node ([speech])."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class SpeechSettings(_Section):
    """Speech node settings; fields are added by the modules that use them."""
