"""`cushion recover run.mcap [-o out.mcap]`: turn a recording cut off by a SIGKILL into a finished MCAP file.

A killed recorder leaves a file without its summary and footer (and perhaps half a chunk at the end): the
project's reader (`mcap_writer.read_mcap`) reads it up to its last complete chunk, but the stock
`mcap.reader.make_reader(f).iter_messages()` seeks to the footer and fails. This rewrites the complete part
into a finished file (default `<name>.recovered.mcap` beside it; the input is never changed), which every
MCAP reader and Foxglove open. A finished input is rewritten the same way.

Exit codes: 0 written, 2 bad arguments (no such file, not an MCAP file, output = input).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from services.runtime.config import _Parser
from services.runtime.errors import ConfigError

from .mcap_writer import MAGIC, recover_mcap


def main(argv: list[str]) -> int:
    p = _Parser(prog="cushion recover", description="Rewrite a (SIGKILLed) MCAP recording into a finished file.")
    p.add_argument("mcap", help="the recording, e.g. runs/<name>/run.mcap")
    p.add_argument("-o", "--out", help="output file (default <name>.recovered.mcap beside the input)")
    args: argparse.Namespace = p.parse_args(argv)
    src = Path(args.mcap)
    if not src.is_file():
        raise ConfigError(f"no such MCAP file: {src}")
    with open(src, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise ConfigError(f"not an MCAP file: {src}")
    dst = Path(args.out) if args.out else src.with_name(f"{src.stem}.recovered.mcap")
    if dst.resolve() == src.resolve():
        raise ConfigError("the output must not be the input (the input is never changed)")
    n = recover_mcap(src, dst)
    print(f"{dst}: {n['messages']} messages on {n['channels']} channels ({n['schemas']} schemas, "
          f"{n['metadata']} metadata records)")
    return 0


if __name__ == "__main__":
    from services.runtime.config import service_main

    service_main(main)
