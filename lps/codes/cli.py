"""``lps codes``: write a Kasami or LS code family as JSON.

Output: ``{"family": "ls", "length": 1151, "codes": [[1, -1, 0, ...], ...]}``, one code per line,
chips ±1 (LS guard chips 0), to stdout or to ``-o FILE.json``.

Examples
--------
>>> main(["--family", "ls", "--length", "71", "--count", "1", "-o", "/dev/null"])
0
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from lps.codes import FAMILIES, code_family
from lps.errors import ConfigError, LpsError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lps codes", description="Write a Kasami or LS code family as JSON.")
    p.add_argument("--family", required=True, help=f"code family: {', '.join(FAMILIES)}")
    p.add_argument("--length", required=True, help="code length: Kasami 255, 1023 (2^n-1); LS 71, 287, 1151")
    p.add_argument("--count", default="4", help="number of codes (default 4)")
    p.add_argument("-o", "--output", help="JSON file to write (default: stdout)")
    return p


def _int(text: str, key: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfigError(key, f"must be an integer, got {text!r}") from None


def to_json(family: str, codes) -> str:
    """JSON text with one code per line (valid JSON, easy to diff)."""
    rows = ",\n".join("    " + json.dumps([int(c) for c in row], separators=(",", ":")) for row in codes)
    return (f'{{\n  "family": {json.dumps(family)},\n  "length": {int(codes.shape[1])},\n'
            f'  "codes": [\n{rows}\n  ]\n}}\n')


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    family = args.family.strip().lower()
    length = _int(args.length, "--length")
    count = _int(args.count, "--count")
    try:
        codes = code_family(family, length, count)
    except ConfigError as exc:  # name the command-line option, not the function argument
        raise ConfigError(f"--{exc.key}", str(exc)[len(exc.key) + 2:]) from None
    text = to_json(family, codes)
    if args.output:
        try:
            Path(args.output).write_text(text)
        except OSError as exc:
            raise LpsError(f"cannot write {args.output}: {exc.strerror}") from None
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
