#!/usr/bin/env python3
"""Write ``dbc/e2e_vectors.csv``: E2E test vectors of every message, from the contract.

For an implementation of the CAN contract written from ``dbc/README.md``
alone: each row is one whole 8-byte frame as this project's contract
(:mod:`cng_contract`, i.e. cantools + autosar-e2e) sends it.

Columns: ``frame_id`` (hex, ``0x...``), ``payload_hex`` (the 8 data bytes,
byte 0 = ``E2E_CRC`` first, lower-case hex without separators).

Rows per message, and per multiplexer page of a multiplexed message, in this
order: counter 0 with every signal at its DBC initial value; counter 14 with
every signal at a raw value one third into its range (enumerations: the
table value there); counter 0 with the same values (the wrap 14 -> 0).

``tests/test_dbc.py`` checks the file against a CRC-8 written in the test and
that running this script gives the same file. Usage::

    scripts/make_e2e_vectors.py [--dbc FILE] [--out dbc/e2e_vectors.csv]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))   # run from a checkout without installing

from cng_contract import E2E_SIGNALS, Contract, MessageSpec  # noqa: E402

DEFAULT_OUT = REPO / "dbc" / "e2e_vectors.csv"
HEADER = "frame_id,payload_hex"


def _pages(spec: MessageSpec) -> list[int | None]:
    """Multiplexer values of ``spec`` (``[None]`` if it is not multiplexed)."""
    muxes = [s for s in spec.signals if s.signal.is_multiplexer]
    if not muxes:
        return [None]
    return sorted(int(k) for k in muxes[0].signal.choices)


def _values(spec: MessageSpec, page: int | None, initial: bool) -> dict[str, float]:
    """Physical values of the signals of one page (initial, or one third into the range)."""
    values: dict[str, float] = {}
    for s in spec.signals:
        if s.name in E2E_SIGNALS:
            continue
        if s.signal.multiplexer_ids and page not in s.signal.multiplexer_ids:
            continue
        if s.signal.is_multiplexer:
            assert page is not None
            values[s.name] = page
            continue
        raw = s.signal.raw_initial if initial else s.lo + (s.hi - s.lo) // 3
        values[s.name] = s.physical(int(raw))
    return values


def vectors(contract: Contract) -> list[tuple[int, bytes]]:
    """(frame id, frame) of every vector, in file order."""
    rows = []
    for spec in sorted(contract.by_id.values(), key=lambda m: m.frame_id):
        for page in _pages(spec):
            sample = _values(spec, page, initial=False)
            for counter, values in ((0, _values(spec, page, initial=True)), (14, sample),
                                    (0, sample)):
                rows.append((spec.frame_id, contract.encode(spec.name, values, counter)))
    return rows


def render(contract: Contract) -> str:
    """The CSV text."""
    lines = [HEADER] + [f"0x{fid:03X},{data.hex()}" for fid, data in vectors(contract)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dbc", help="DBC file (default: the project's)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="CSV to write")
    args = ap.parse_args(argv)
    try:
        contract = Contract(args.dbc)
    except (FileNotFoundError, ValueError) as exc:
        print(f"make_e2e_vectors: {exc}", file=sys.stderr)
        return 2
    text = render(contract)
    args.out.write_text(text, encoding="ascii", newline="\n")
    print(f"{text.count(chr(10)) - 1} vectors written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
