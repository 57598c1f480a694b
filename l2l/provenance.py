"""Where imported weights came from, as a config field: a result then names its source."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

AUTHORS_REPOSITORY = "IGITUGraz/RapidLearningInMemoryComputing"
AUTHORS_COMMIT = "cc689bdf89833e6c765a35fa0f31b9b153b59f9c"
"""The study authors' public code and the commit their released weights were taken from."""


class ImportedWeights(BaseModel):
    """A released weight file: its name and digest, and where in which repository it lives."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    file: str = Field(description="the imported file's name")
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    repository: str = AUTHORS_REPOSITORY
    commit: str = Field(AUTHORS_COMMIT, pattern=r"^[0-9a-f]{40}$")
    path: str = Field(description="the file's path in that repository")

    @classmethod
    def of(cls, file: str | os.PathLike[str], path: str) -> ImportedWeights:
        """The record of ``file``, released as ``path`` of the authors' repository."""
        file = Path(file)
        return cls(file=file.name, sha256=hashlib.sha256(file.read_bytes()).hexdigest(), path=path)
