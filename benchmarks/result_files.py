"""What the scripts that combine earlier runs (``lofo.py --table-only``, ``paper_tables.py --merge``,
``capacity_ladder.py --merge``) share:
reading a run's JSON with an error that names the file and the fix, and telling two copies of one row apart
from two different runs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any


def read_run(path: Path, who: str, hint: str) -> Any:
    """The JSON at ``path``; a missing or unreadable file stops the script with ``"{who} {path}: ...; {hint}"``."""
    if not path.is_file():
        raise SystemExit(f"{who} {path}: no such file; {hint}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SystemExit(f"{who} {path} is not JSON ({err}); {hint}") from None


def same_numbers(a: Any, b: Any) -> bool:
    """Whether two rows hold the same numbers, NaN included (``float('nan') != float('nan')``, but their JSON is
    equal)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


SANDBOX_KEY = "sandbox_sha256"  # each row's record of the weights it ran on


def sandbox_sha256(weights: str | Path | None) -> str:
    """The SHA-256 of a sandbox weights file (``None``: the shipped one), the name rows record it under: "shipped"
    has named two different models since session 28, a digest names one."""
    from tokenadapt.synthetic.sandbox import default_weights_path

    path = Path(weights) if weights is not None else default_weights_path()
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def one_sandbox(rows: list[tuple[str, dict]], who: str) -> None:
    """Check that every ``(file, row)`` records one sandbox digest, or none does (runs made before rows recorded it).
    Rows from two sandboxes, or recorded rows beside unrecorded ones, stop the script naming a file of each: a table
    mixing them would report what no single model did."""
    seen: dict[str | None, str] = {}
    for path, row in rows:
        seen.setdefault(row.get(SANDBOX_KEY), path)
    if len(seen) > 1:
        (a, path_a), (b, path_b) = list(seen.items())[:2]
        raise SystemExit(f"{who} {path_a} has rows of sandbox {_short(a)} and {path_b} rows of sandbox {_short(b)}; "
                         "combine runs made on one sandbox (--weights), or run the missing rows again on it")


def recorded_sandbox(seeds: dict[str, dict]) -> str | None:
    """The weights digest the rows of ``{seed: {name: row}}`` record (one sandbox's, as ``one_sandbox`` checked), or
    ``None`` when they record none."""
    return next((row.get(SANDBOX_KEY) for rows in seeds.values() for row in rows.values()), None)


def check_sandbox(recorded: str | None, weights: str | Path | None, who: str, *, unrecorded_ok: bool) -> str:
    """``weights``' digest, after checking it is the one the earlier rows ``recorded``; rows that record none pass
    only where ``unrecorded_ok`` (rewriting an old report), never beside new rows."""
    now = sandbox_sha256(weights)
    name = weights or "the shipped sandbox"
    if recorded is None and not unrecorded_ok:
        raise SystemExit(f"{who} the earlier rows record no sandbox (run before rows recorded its SHA-256), so new "
                         f"rows on {name} ({_short(now)}) cannot join them; write this run to a new --out")
    if recorded is not None and recorded != now:
        raise SystemExit(f"{who} the earlier rows ran on sandbox {_short(recorded)}, but --weights {name} is "
                         f"{_short(now)}; pass the weights they ran on, or write this run to a new --out")
    return now


def _short(digest: str | None) -> str:
    return "(not recorded)" if digest is None else f"sha256 {digest[:12]}..."
