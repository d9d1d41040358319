"""`python -m core <command> ...`: the engine's command line. Each command lives in its own
module that exposes `add_arguments(parser)` and `run(args) -> int`."""
from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback

# command -> (module relative to core, e.g. ".cli_info", one-line help)
TRACEBACK_ENV = "EDITABLE_HUMANS_TRACEBACK"  # =1: an error shows its traceback too (debugging)
COMMANDS: dict[str, tuple[str, str]] = {
    "evaluate": (".workflow.evaluate", "Fitting accuracy (Chamfer, NC, F-score) of meshes or of a model on a held-out set, with baselines"),
    "import-official": (".official", "Convert an official editable-humans .pth (SMPL-X) into an Editable Humans checkpoint"),
    "info": (".cli_info", "Body model, vertex/face counts, dictionary size and decoder config"),
    "register": (".register_cli", "Register the body model (pose and shape) to a raw scan: writes the posed body OBJ + parameter json"),
    "synth": (".synth.cli", "Generate synthetic clothed, textured scans (CustomHumans layout)"),
    "train": (".train.cli", "Train the shared decoders and codebook dictionaries on a folder of scans"),
}


def main(argv: list[str] | None = None) -> int:
    """Run one command; bad input (a missing file, an unreadable checkpoint or json, a value a
    command refuses) is printed as `error: ...` on stderr and returns 2, without a traceback
    unless $EDITABLE_HUMANS_TRACEBACK is 1 (a ValueError may also be a bug worth a traceback)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="python -m core", description="Editable Humans engine")
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = argv[0] if argv else None
    for name, (module_name, help_text) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:  # its module only: most import torch (~2 s), which a refusal need not wait for
            importlib.import_module(module_name, __package__).add_arguments(command_parser)
    args = parser.parse_args(argv)
    args.argv = argv  # the command line as given, e.g. for evaluate's recorded command
    module = importlib.import_module(COMMANDS[args.command][0], __package__)
    try:
        return int(module.run(args) or 0)
    # CheckpointError, RegistrationError and json.JSONDecodeError are ValueErrors; OSError covers
    # missing or unreadable files (FileNotFoundError, IsADirectoryError, PermissionError); MemoryError
    # settings that ask for too much (numpy's "Unable to allocate 38.5 GiB ...").
    except (ValueError, OSError, MemoryError) as error:
        if os.environ.get(TRACEBACK_ENV) == "1":
            traceback.print_exc()
        hint = " (out of memory: choose smaller settings)" if isinstance(error, MemoryError) else ""
        print(f"error: {error}{hint}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C where a command has no handling of its own (train has): one line
        print(f"{args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
