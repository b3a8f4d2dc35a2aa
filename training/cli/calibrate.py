"""`giga-tof calibrate`: fit a model's depth confidence on training data and write the
model file with it (giga_tof_train.calibration; the method in docs/DEPTH.md)."""
from __future__ import annotations

import json
from pathlib import Path

import click


@click.command("calibrate")
@click.argument("model")
@click.argument("data", nargs=-1, required=True,
                type=click.Path(exists=True, file_okay=False, path_type=Path))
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
    """Fit the confidence of MODEL (name or file) on the synthetic sequences in the DATA
    folders (training splits: never the test data; include sequences with edge noise so
    that the confidence sees mixed pixels) and write OUT: the same weights with the fitted
    confidence in its metadata. The report gives coverage, valid-marked outliers, MAE and
    RMSE on DATA at the fitted threshold.

    Example: giga-tof calibrate giga-tof-dvtof data/dvtof-train/train -o calibrated.safetensors
    """
    from giga_tof_train import calibration
    from giga_tof_train.synth.dataset import find_sequences, load_sequence

    from giga_tof_cl import Engine
    from giga_tof_cl.errors import InputError
    from giga_tof_cl.io import atomic_write
    from giga_tof_cl.layers import TEMPORAL_ARCHITECTURES
    from giga_tof_cl.modelfile import load_model, resolve_model, save_model

    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    path = resolve_model(model)
    tensors, metadata = load_model(path)
    sequences = [seq for folder in data for seq in find_sequences(folder)]
    with Engine(path, device) as engine:
        features, errors = calibration.collect(engine, sequences, load_sequence, every)
        temporal = engine.architecture in TEMPORAL_ARCHITECTURES
    fitted = calibration.fit(features, errors, reject)
    if temporal:      # the temporal confidence on top (docs/DEPTH.md §4): a second pass
        with Engine(path, device, min_confidence=0.0) as engine:
            fitted, conf, errors = calibration.fit_temporal(engine, sequences, load_sequence,
                                                            fitted, features, every, reject)
        report = calibration.confidence_report(conf, errors, fitted.min_confidence)
    else:
        report = calibration.coverage_report(features, errors, fitted)
    metadata = {**metadata, "confidence": fitted.to_metadata()}
    provenance = dict(metadata.get("provenance") or {})
    provenance["confidence_calibration"] = {"data": [str(d) for d in data],
                                            "sequences": len(sequences),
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


@click.command("reliability")
@click.argument("data", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--model", "-m", "models", multiple=True,
              help="Model name or file (repeatable) [the three shipped models].")
@click.option("--every", type=int, default=1, show_default=True, help="Use every N-th frame.")
@click.option("--device", default=None, help="OpenCL device (see `giga-tof devices`).")
@click.option("--figure", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the reliability plot (PNG) here.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the decile rows as JSON.")
def reliability(data, models, every, device, figure, json_path):
    """Check the confidence calibration on held-out DATA: per confidence decile, the mean
    confidence, the observed inlier and outlier (|error| > 0.3 m) rates and the MAE of the
    delivered depth (every usable ground-truth-valid pixel, the threshold aside).
    Calibrated: predicted ~ observed, and the outlier rate does not rise with confidence.

    Example: giga-tof reliability data/dvtof-test/test --figure reliability.png
    """
    from giga_tof_train import calibration
    from giga_tof_train.synth.dataset import find_sequences, load_sequence

    from giga_tof_cl import Engine
    from giga_tof_cl.errors import InputError
    from giga_tof_cl.io import atomic_write
    from giga_tof_cl.modelfile import shipped_models

    if every < 1:
        raise InputError(f"--every must be at least 1, got {every}")
    models = models or tuple(shipped_models())
    sequences = find_sequences(data)
    table = {}
    for model in models:
        confs, errs = [], []
        with Engine(model, device, min_confidence=0.0) as engine:
            for t, frame, out in calibration.streamed(engine, sequences, load_sequence):
                if t % every:
                    continue
                gt = frame.channels["gt.depth"]
                keep = calibration.gt_valid(gt) & out["valid"]
                confs.append(out["confidence"][keep])
                errs.append(abs(out["depth"][keep] - gt[keep]))
        import numpy as np

        rows = calibration.reliability(np.concatenate(confs), np.concatenate(errs))
        table[str(model)] = rows
        click.echo(f"{model}: decile  confidence  outliers  MAE (m)")
        for i, r in enumerate(rows, 1):
            click.echo(f"  {i:2d}  {r['confidence']:.6f}  {100 * r['outliers']:.4f} %  "
                       f"{r['MAE']:.4f}")
    if figure:
        from giga_tof_train import figures

        figures.reliability_figure(table, figure, title=f"confidence reliability on {data}")
    if json_path:
        import json

        with atomic_write(json_path) as tmp:
            tmp.write_text(json.dumps(table, indent=1))
