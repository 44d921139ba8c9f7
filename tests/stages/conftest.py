"""Fixtures of the stage tests (defined in stagekit, so that test modules can import helpers)."""

from stagekit import deps, logs, recording

__all__ = ["deps", "logs", "recording"]
