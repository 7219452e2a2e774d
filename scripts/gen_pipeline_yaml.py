"""Regenerate pipeline.yaml from the config dataclasses (defaults and field docs)."""

import dataclasses
from pathlib import Path

import yaml

from wam4d.config import PipelineConfig
from wam4d.configtools import to_dict


def emit(obj, indent, lines):
    for f in dataclasses.fields(obj):
        value, doc, pad = getattr(obj, f.name), f.metadata.get("doc", ""), "  " * indent
        comment = f"  # {doc}" if doc else ""
        if dataclasses.is_dataclass(value):
            lines.append(f"{pad}# {f.name}:{comment}")
            emit(value, indent + 1, lines)
        else:
            text = yaml.safe_dump(to_dict(value), default_flow_style=True).strip()
            lines.append(f"{pad}# {f.name}: {text.removesuffix('...').strip()}{comment}")


def main():
    lines = ["# wam4d pipeline: one section per stage. Every key is optional; each is shown here,",
             "# commented out, with its default. Uncomment a key to set it: a key set here (or on the",
             "# command line) is never replaced by a `wam4d run` profile, even when it equals the default.",
             "# Override any value on the command line: wam4d train --train.steps=100", ""]
    cfg = PipelineConfig()
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        lines.append(f"{f.name}:  # {(type(section).__doc__ or '').strip().splitlines()[0]}")
        emit(section, 1, lines)
        lines.append("")
    Path(__file__).resolve().parents[1].joinpath("pipeline.yaml").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
