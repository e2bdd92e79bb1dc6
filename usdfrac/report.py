"""What a run found and did: issues, per-prim results, the run report and its exit code.

Stages raise `PrimError` for a problem that stops one prim; the pipeline turns it into an `Issue`
and goes on with the other prims. Exit codes are stable (documented in the README).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

EXIT_OK = 0  # all prims done (warnings allowed)
EXIT_PRIM_FAILED = 1  # some prims failed, the others were written
EXIT_INPUT_ERROR = 2  # usage error, unreadable input file or corrupt model weights
EXIT_INTERNAL_ERROR = 3  # a bug: please report it with the JSON report

ERROR = "error"
WARNING = "warning"


def sha256_file(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes (inputs in the report, model weights against their card)."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


@dataclass(frozen=True)
class Issue:
    severity: str  # "error" or "warning"
    code: str  # stable, machine-readable, e.g. "open-boundary"
    prim: str  # prim path ("" for stage-level issues)
    message: str


class PrimError(Exception):
    """A problem that stops one prim; carries the stable issue code."""

    def __init__(self, code: str, prim: str, message: str):
        super().__init__(f"{prim}: {message}")
        self.issue = Issue(ERROR, code, prim, message)


class InputError(Exception):
    """A problem with the whole input (unreadable file, bad option): exit code 2."""


@dataclass
class PrimResult:
    prim: str
    status: str = "pending"  # "done", "cached", "failed", "planned" (dry run), "shared"
    cache: str = ""  # "hit": every payload came from the cache, "miss", "off" (no cache); "" not looked up
    parameters: dict = field(default_factory=dict)
    content_hash: str = ""
    pieces: int = 0
    groups: dict[str, int] = field(default_factory=dict)  # variant name -> group count
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    outputs: list[str] = field(default_factory=list)
    # variant name -> {"mergedGroups": groups under usdfrac:minFragmentSize merged into a neighbour,
    #                  "droppedBonds": bonds under the area floor, held by no joint,
    #                  "foldedBonds": bonds closing a cycle, held by the joint tree's cuts (collection.joint_tree)}
    dust: dict[str, dict[str, int]] = field(default_factory=dict)
    issues: list[Issue] = field(default_factory=list)


@dataclass
class Report:
    tool: dict = field(default_factory=dict)  # usdfrac and dependency versions
    inputs: list[dict] = field(default_factory=list)  # {"path", "sha256"}
    output: str = ""
    prims: list[PrimResult] = field(default_factory=list)
    issues: list[Issue] = field(default_factory=list)  # stage-level issues

    @property
    def all_issues(self) -> list[Issue]:
        return self.issues + [issue for prim in self.prims for issue in prim.issues]

    @property
    def exit_code(self) -> int:
        issues = self.all_issues
        if any(issue.code == "internal-error" for issue in issues):
            return EXIT_INTERNAL_ERROR
        if any(issue.severity == ERROR for issue in issues):
            return EXIT_PRIM_FAILED
        return EXIT_OK

    def to_json(self, *, timings: bool = True) -> str:
        data = asdict(self)
        if not timings:  # for byte-comparable reports
            for prim in data["prims"]:
                prim["timings"] = {}
        data["exit_code"] = self.exit_code
        return json.dumps(data, indent=2, sort_keys=True) + "\n"

    def write(self, path: str | Path) -> None:
        _write_atomic(Path(path), self.to_json())


@dataclass
class BatchReport:
    """A library run: one Report per scene, and the scenes that could not be opened."""

    reports: list[Report] = field(default_factory=list)
    errors: list[dict] = field(default_factory=list)  # {"scene", "message"}: exit code 2 for the run
    shard: str | None = None  # "I/N" when the run was one shard

    @property
    def prims(self) -> list[PrimResult]:
        return [prim for report in self.reports for prim in report.prims]

    @property
    def exit_code(self) -> int:
        codes = [report.exit_code for report in self.reports] + [EXIT_INPUT_ERROR] * bool(self.errors)
        return max(codes, default=EXIT_OK)

    def to_json(self, *, timings: bool = True) -> str:
        data = {"scenes": [json.loads(report.to_json(timings=timings)) for report in self.reports],
                "errors": self.errors, "shard": self.shard, "exit_code": self.exit_code}
        return json.dumps(data, indent=2, sort_keys=True) + "\n"

    def write(self, path: str | Path) -> None:
        _write_atomic(Path(path), self.to_json())


def _write_atomic(path: Path, text: str) -> None:
    """Write a report atomically (temporary file, then rename). Raises OSError."""
    from .files import write_atomically

    write_atomically(path, text.encode())
