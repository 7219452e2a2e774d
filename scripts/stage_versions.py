"""Record (or check) the code hash of every stage at its declared version (wam4d/code_version.py).

    python scripts/stage_versions.py            # check: which stages changed since recorded
    python scripts/stage_versions.py --record   # after deciding whether to bump a version
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from wam4d.code_version import CODE_VERSIONS, source_hash

RECORD = Path(__file__).resolve().parents[1] / "tests" / "stage_sources.json"


def current() -> dict[str, dict[str, object]]:
    return {stage: {"version": v, "sources": source_hash(stage)} for stage, v in CODE_VERSIONS.items()}


def changed(recorded: dict[str, dict[str, object]], now: dict[str, dict[str, object]]) -> list[str]:
    """Stages whose code differs from the hash recorded for their current version."""
    return [s for s, e in now.items() if recorded.get(s, {}) != e
            and recorded.get(s, {}).get("version") == e["version"]]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--record", action="store_true", help="write the current hashes")
    args = ap.parse_args()
    now = current()
    if args.record:
        RECORD.write_text(json.dumps(now, indent=1, sort_keys=True) + "\n")
        print(f"recorded {RECORD}")
        return 0
    recorded = json.loads(RECORD.read_text()) if RECORD.exists() else {}
    for stage, entry in now.items():
        was = recorded.get(stage, {})
        state = "same" if was == entry else "bumped" if was.get("version") != entry["version"] else "CHANGED"
        print(f"{stage:8s} version {entry['version']}  {entry['sources']}  {state}")
    return 1 if changed(recorded, now) else 0


if __name__ == "__main__":
    raise SystemExit(main())
