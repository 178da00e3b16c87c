"""``pih export``: a trained controller as one ONNX graph for deployment (see :mod:`pih.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``export`` and its options."""
    p = subparsers.add_parser(
        "export", help="write a trained controller as one ONNX graph",
        description="Write the whole controller of a run folder (image encoder, feature MLP, head and normalisation) "
                    "as one ONNX graph whose inputs are the raw observations it reads (uint8 image, F/T in N and N*m, "
                    "tip position in m) and whose output is the action in metres, any batch size. The controller, "
                    "its environment config and provenance are stored in the model's metadata. The file is checked "
                    "with onnx.checker and against PyTorch before it is written.",
    )
    p.add_argument("--checkpoint", type=Path, required=True, help="run folder written by `pih train`")
    p.add_argument("--out", type=Path, default=Path("policy.onnx"), help="ONNX file to write (default policy.onnx)")
    p.add_argument("--force", action="store_true", help="replace an existing --out file")
    p.add_argument("--precision", choices=("fp32", "int8"), default="fp32",
                   help="fp32 (default), or int8: ONNX Runtime static quantisation of the image trunk (the F/T "
                        "and tip path and the head stay fp32), calibrated on the training split of the checkpoint's "
                        "demonstrations, checked against fp32 on its test split and in closed loop (--closed-loop) "
                        "(bf16: ONNX Runtime's CPU provider has no bf16 kernels)")
    p.add_argument("--calibration-data", type=Path, default=None,
                   help="demonstration file for int8 calibration and its check (default: the checkpoint's own)")
    p.add_argument("--closed-loop", type=int, default=None, metavar="N",
                   help="int8: insertions of the closed-loop check, the int8 and fp32 files rolled out from the same "
                        "initial conditions; the int8 file is written only if it loses at most 3 points of full "
                        "insertion (default 100; 0 skips the check)")
    p.set_defaults(func=run)
    return p


def _calibration_data(args: argparse.Namespace) -> Path:
    from pih.errors import PihError
    from pih.evaluate import read_checkpoint_config

    if args.calibration_data is not None:
        path, recorded = args.calibration_data, None
    else:
        dataset = read_checkpoint_config(args.checkpoint).get("dataset") or {}
        path, recorded = Path(str(dataset.get("path", ""))), dataset.get("fingerprint")
    if not path.is_file():
        raise PihError(f"int8 calibration needs the demonstrations the checkpoint was trained on ({path} is not a "
                       "file); pass --calibration-data DEMOS.hdf5")
    if recorded is not None:  # the recorded path, as the training typed it, may name another file from here
        from pih.data.features import dataset_fingerprint

        if dataset_fingerprint(path) != recorded:
            raise PihError(f"{path} is not the demonstration file {args.checkpoint} was trained on (another "
                           "fingerprint; the checkpoint records the path as it was given); pass --calibration-data "
                           "DEMOS.hdf5")
    return path


def _check_has_image(checkpoint: Path) -> None:
    """:class:`PihError` before anything is exported when the checkpoint's controller reads no
    image: int8 quantises the image trunk alone, so it would have nothing to quantise."""
    from pih.errors import PihError
    from pih.evaluate import read_checkpoint_config

    spec = read_checkpoint_config(checkpoint).get("controller")
    if isinstance(spec, dict) and spec.get("image") is False:
        raise PihError(f"{checkpoint}: the controller {spec.get('name')} has no image encoder, so int8 (which "
                       "quantises the image trunk) has nothing to quantise; keep fp32")


def run(args: argparse.Namespace) -> int:
    """Export as ``args`` say; print one summary line per file written; exit status 0."""
    import dataclasses
    import shutil
    import tempfile

    from pih.closed_loop_check import EPISODES, closed_loop_check
    from pih.errors import PihError
    from pih.export import _check_out, export
    from pih.io import output_path

    if args.precision == "fp32":
        if args.closed_loop is not None:
            raise PihError("--closed-loop checks an int8 file against fp32; the fp32 file equals PyTorch to 1e-5 m")
        if args.calibration_data is not None:
            raise PihError("--calibration-data calibrates an int8 export; an fp32 one needs no data "
                           "(add --precision int8)")
        print(export(args.checkpoint, args.out, force=args.force).line())
        return 0
    from pih.quantize import quantize_policy

    episodes = EPISODES if args.closed_loop is None else args.closed_loop
    if episodes < 0:
        raise PihError(f"--closed-loop must be 0 (no check) or a number of insertions, not {episodes}")
    _check_out(args.out, args.force)
    _check_has_image(args.checkpoint)
    data = _calibration_data(args)
    with tempfile.TemporaryDirectory(prefix="pih-export-") as tmp:
        fp32, int8 = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        print(export(args.checkpoint, fp32).line().replace(str(fp32), "(fp32 reference)"))
        summary = quantize_policy(fp32, int8, data)
        if episodes:
            check = closed_loop_check(fp32, int8, episodes)
            print(check.line())
            if not check.passed:
                raise PihError(f"int8 export loses in closed loop: {check.effect.effect:+.1f} points of full insertion "
                               f"against fp32 over {check.effect.n} paired insertions (open loop: p99 "
                               f"{summary.error.p99_mm:.3f} mm); keep fp32")
        with output_path(args.out, args.force) as out:
            shutil.copyfile(int8, out)
        print(dataclasses.replace(summary, out=args.out).line())  # what was written, where
    return 0
