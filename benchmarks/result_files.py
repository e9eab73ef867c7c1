"""What the scripts that combine earlier runs (``lofo.py --table-only``, ``paper_tables.py --merge``,
``capacity_ladder.py --merge``) share:
reading a run's JSON with an error that names the file and the fix, and telling two copies of one row apart
from two different runs.
"""

from __future__ import annotations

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
