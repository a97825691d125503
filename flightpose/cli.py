"""The one `flightpose` command. Verbs import their module only when called, so the flight runtime
never loads torch and `serve` starts fast."""

from __future__ import annotations

import importlib
import importlib.util
import sys

# verb: (module, function, extra it needs or None, one-line help)
VERBS: dict[str, tuple[str, str, str | None, str]] = {
    "demo": ("sim_link.demo", "main", "hil", "the whole system on an approach sequence, no argument needed"),
    "serve": ("flightpose.service.cli", "main", None, "the onboard pose service over ZeroMQ"),
    "health": ("flightpose.service.health", "main", None, "print the service's latest health message"),
    "bench": ("flightpose.measure.bench", "main", None, "FPS and latency of the flight pipeline"),
    "info": ("flightpose.estimate.model", "info_main", None, "print a model's card from its metadata"),
    "eval": (
        "flightpose.measure.eval_cli",
        "main",
        None,
        "accuracy of a model on a BOP split (flight pipeline)",
    ),
    "synth": ("sim_link.synth", "main", None, "render a SwissCube-like dataset in BOP layout"),
    "train": ("export.train", "main", "train", "train the WDR network"),
    "export": ("export.onnx_export", "main", "train", "freeze a checkpoint into the ONNX artifact"),
    "record": ("sim_link.recording", "record_main", "hil", "record a live frame stream to MCAP"),
    "bop2mcap": ("sim_link.recording", "bop_main", "hil", "turn a BOP split into an MCAP recording"),
    "replay": ("sim_link.replay", "main", "hil", "replay a recording into the service and report"),
    "camera": (
        "sim_link.camera_link",
        "main",
        None,
        "publish frames as a flight camera (live render or recording)",
    ),
    "keys": ("flightpose.wire.auth", "keys_main", None, "make a CURVE key pair for authenticated links"),
}

_EXTRA_PACKAGES = {"train": ("torch", "tqdm"), "hil": ("mcap", "mcap_protobuf", "foxglove_schemas_protobuf")}


def usage() -> str:
    lines = ["usage: flightpose VERB [options]   (flightpose VERB --help for a verb's options)", "", "verbs:"]
    lines += [f"  {verb:<9} {help_}" for verb, (_, _, _, help_) in VERBS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:  # a verb is required: usage on stderr, as argparse does for a missing argument
        print(f"flightpose: a verb is required\n\n{usage()}", file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    if argv[0] == "--version":
        from flightpose import __version__

        print(f"flightpose {__version__}")
        return 0
    verb, rest = argv[0], argv[1:]
    if verb not in VERBS:
        print(f"flightpose: unknown verb '{verb}'\n\n{usage()}", file=sys.stderr)
        return 2
    module_name, func_name, extra, _ = VERBS[verb]
    if extra:
        for package in _EXTRA_PACKAGES[extra]:
            if importlib.util.find_spec(package) is None:
                print(
                    f"flightpose {verb}: needs the '{extra}' extra ({package} is missing): "
                    f"pip install 'flightpose[{extra}]'",
                    file=sys.stderr,
                )
                return 2
    func = getattr(importlib.import_module(module_name), func_name)
    try:
        return int(func(rest) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
