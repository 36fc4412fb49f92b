"""``rigdata validate``: check a capture directory against its contract.

Checks the manifest against ``schemas/capture.schema.json``, cross-field
consistency, that every referenced file exists and decodes, that image sizes
and bit depths agree with the manifest and that declared dual-pixel pairs are
present. Every problem is reported, not only the first.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from rigdata.io.capture import Capture, Problem, check_capture

__all__ = ["ValidationReport", "run"]


@dataclass(frozen=True)
class ValidationReport:
    capture_dir: Path
    capture: Capture | None
    problems: tuple[Problem, ...]

    @property
    def errors(self) -> list[Problem]:
        return [p for p in self.problems if p.severity == "error"]

    @property
    def ok(self) -> bool:
        return self.capture is not None and not self.errors


def run(capture_dir: str | Path) -> ValidationReport:
    """Validate one capture directory; never raises on bad input."""
    cap, problems = check_capture(capture_dir)
    return ValidationReport(Path(capture_dir), cap, tuple(problems))
