"""`giga-tof calibrate`: fit a model's depth confidence on training data and write the
model file with it (giga_tof_train.calibration; the method in docs/DEPTH.md)."""
from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("calibrate")
@click.argument("model")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("-o", "--out", "out", required=True, type=click.Path(dir_okay=False, path_type=Path),
              help="The calibrated model file to write (.safetensors).")
@click.option("--every", type=int, default=4, show_default=True,
              help="Use every N-th frame of each sequence (the stream still runs through all).")
@click.option("--reject", type=float, default=0.015, show_default=True,
              help="Fraction of the training pixels below the default threshold.")
@click.option("--device", default=None, help="OpenCL device (see `giga-tof devices`).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the calibration and its training-data report as JSON.")
def calibrate(model, data, out, every, reject, device, json_path):
    """Fit the confidence of MODEL (name or file) on the synthetic sequences in DATA (a
    training split: never the test data) and write OUT: the same weights with the fitted
    confidence in its metadata. The report gives coverage, valid-marked outliers, MAE and
    RMSE on DATA at the fitted threshold.

    Example: giga-tof calibrate giga-tof-dvtof data/dvtof-train/train -o calibrated.safetensors
    """
    from giga_tof_train import calibration
    from giga_tof_train.synth.dataset import find_sequences, load_sequence

    from giga_tof_cl import Engine
    from giga_tof_cl.errors import InputError
    from giga_tof_cl.io import atomic_write
    from giga_tof_cl.modelfile import load_model, resolve_model, save_model

    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    path = resolve_model(model)
    tensors, metadata = load_model(path)
    sequences = find_sequences(data)
    with Engine(path, device) as engine:
        features, errors = calibration.collect(engine, sequences, load_sequence, every)
    fitted = calibration.fit(features, errors, reject)
    report = calibration.coverage_report(features, errors, fitted)
    metadata = {**metadata, "confidence": fitted.to_metadata()}
    provenance = dict(metadata.get("provenance") or {})
    provenance["confidence_calibration"] = {"data": str(data), "sequences": len(sequences),
                                            "every": every, "reject": reject, **report}
    metadata["provenance"] = provenance
    save_model(out, tensors, metadata)
    if json_path:
        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps({"confidence": fitted.to_metadata(), **report}, indent=1))
    click.echo(f"calibrated {model} on {report['pixels']} pixels of {len(sequences)} sequences: "
               f"min_confidence {fitted.min_confidence:.4f}, coverage {report['coverage']:.4f}, "
               f"outliers {100 * report['outliers']:.4f} % (all pixels "
               f"{100 * report['outliers_all']:.4f} %), MAE {report['MAE_valid']:.4f} m, "
               f"RMSE {report['RMSE_valid']:.4f} m -> {out}")
