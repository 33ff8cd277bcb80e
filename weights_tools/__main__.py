"""``python -m weights_tools``: convert, inspect and verify VSFormer weights.

    convert OFFICIAL.pth OUT.safetensors [--variant default|light]
    half IN.safetensors OUT.safetensors [--keep-float32 PREFIXES]   (float16 storage of the parameters)
    inspect FILE                       (.safetensors or official .pth)
    verify CHECKPOINT REFERENCE.npz [--variant default|light] [--device cpu|cuda] [--reference-path]

Exit status: 0 on success (verify: every gating check within tolerance), 1 when verify finds
a difference, 2 for unusable input (the message is one line: ``error: ...``).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vsmatch.errors import VsmatchError


def _cmd_convert(args: argparse.Namespace) -> int:
    from .convert import convert_file

    meta = convert_file(args.src, args.dst, args.variant)
    print(
        f"wrote {args.dst}: {meta['variant']} VSFormer, {int(meta['num_parameters']):,} parameters "
        f"(source sha256 {meta['source_sha256'][:16]}...)"
    )
    return 0


def _cmd_half(args: argparse.Namespace) -> int:
    from .convert import FLOAT32_PREFIXES, half_file

    keep = FLOAT32_PREFIXES if args.keep_float32 is None else tuple(
        p.strip() for p in args.keep_float32.split(",") if p.strip())
    half_file(args.src, args.dst, keep_float32=keep)
    before, after = Path(args.src).stat().st_size, Path(args.dst).stat().st_size
    print(f"wrote {args.dst}: {after:,} bytes ({after / before:.0%} of {before:,}), parameters as float16"
          + (f" except under {', '.join(keep)}" if keep else ""))
    return 0


def _count(sd) -> int:
    from .convert import _is_buffer

    return sum(v.numel() for k, v in sd.items() if not _is_buffer(k))


def _cmd_inspect(args: argparse.Namespace) -> int:
    from .convert import OFFICIAL_PARAMS, convert_state_dict, detect_variant, file_sha256, read_official

    from vsmatch.errors import WeightsError

    path = Path(args.file)
    if not path.is_file():
        raise WeightsError(f"weights file not found: {path}")
    print(f"file:       {path} ({path.stat().st_size:,} bytes, sha256 {file_sha256(path)[:16]}...)")
    if path.suffix == ".safetensors":
        from vsmatch.model.loading import config_from_metadata, read_safetensors
        from vsmatch.model.vsformer import build_from_state_dict

        tensors, meta = read_safetensors(path)
        net = build_from_state_dict(tensors, config_from_metadata(meta, path), path)
        print("format:     vsmatch safetensors")
        print(f"variant:    {net.variant}")
        print(f"parameters: {net.num_parameters():,}")
        print(f"tensors:    {len(tensors)}")
        for k in sorted(meta):
            print(f"  {k}: {meta[k]}")
        return 0
    sd = read_official(path)
    variant = detect_variant(sd)
    ours, config = convert_state_dict(sd, variant, source=str(path))
    total = _count(sd)
    used = _count(ours)
    print("format:     official VSFormer checkpoint (torch.load weights_only)")
    print(f"variant:    {variant}")
    print(f"parameters: {used:,} used ({total:,} in the official state_dict, {total - used:,} never used)")
    print(f"keys:       {len(sd)}")
    if total != OFFICIAL_PARAMS[variant]:
        print(f"note: the official {variant} model has {OFFICIAL_PARAMS[variant]:,} parameters")
    return 0


def _cmd_verify(args: argparse.Namespace) -> int:
    from .verify import verify

    results = verify(args.checkpoint, args.reference, args.variant, args.device, fast=not args.reference_path)
    gating = [r for r in results if r.gating]
    failed = [r for r in gating if not r.passed]
    print(f"{len(gating) - len(failed)}/{len(gating)} gating checks passed" + ("" if not failed else ": FAIL"))
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m weights_tools", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("convert", help="official .pth -> vsmatch .safetensors")
    c.add_argument("src")
    c.add_argument("dst")
    c.add_argument("--variant", choices=["default", "light"], default=None, help="expected variant (auto-detected)")
    c.set_defaults(fn=_cmd_convert)
    h = sub.add_parser("half", help="vsmatch .safetensors -> the same with float16 parameters (half the size)")
    h.add_argument("src")
    h.add_argument("dst")
    h.add_argument("--keep-float32", default=None, metavar="PREFIXES",
                   help="comma-separated parameter-name prefixes kept float32 (default: the first "
                        "stage, weights_tools.convert.FLOAT32_PREFIXES; '' halves every parameter)")
    h.set_defaults(fn=_cmd_half)
    i = sub.add_parser("inspect", help="variant, parameter count and metadata of a weights file")
    i.add_argument("file")
    i.set_defaults(fn=_cmd_inspect)
    v = sub.add_parser("verify", help="replay official reference outputs (FIXTURES.md format)")
    v.add_argument("checkpoint")
    v.add_argument("reference")
    v.add_argument("--variant", choices=["default", "light"], default=None)
    v.add_argument("--device", default="cpu")
    v.add_argument("--reference-path", action="store_true", help="use the plain eager layers instead of the fused ones")
    v.set_defaults(fn=_cmd_verify)
    args = p.parse_args(argv)
    try:
        return args.fn(args)
    except VsmatchError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
