"""MATLAB export: the gain file as named variables of a ``.mat`` file (scipy.io.savemat).

Two layouts, one per law (documented in ``docs/gainfile.md``), MATLAB 5
format, variable names of at most 31 characters:

* ``fjr-opt/gains-mat/1`` (:data:`MAT_LAYOUT`, the set-point law): the same
  content as the CSV export, one variable per item (row vectors, ``K`` an
  ``r x 5`` matrix, text as char arrays, lists of text as cell arrays), plus
  ``gainfile_json``, the whole gain file as JSON text (provenance,
  certificate).
* ``fjr-opt/gains-mat-tracking/1`` (:data:`MAT_TRACKING_LAYOUT`, the
  tracking law): the same content as its CSV export; the parameters, the
  friction sets and the move tables as structs (``move.<set>.<end>.T_a``),
  the payload bands as a cell array of structs; and ``gainfile_json``.
"""

from __future__ import annotations

import io
import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np
from scipy import io as sio

from ..controller import law_kind
from ._common import atomic_write_bytes, flat_content, load_for_export, tracking_content

__all__ = ["MAT_LAYOUT", "MAT_TRACKING_LAYOUT", "export_mat", "mat_variables"]

#: Version of the set-point law's .mat layout (variable ``layout``).
MAT_LAYOUT = "fjr-opt/gains-mat/1"
#: Version of the tracking law's .mat layout (variable ``layout``).
MAT_TRACKING_LAYOUT = "fjr-opt/gains-mat-tracking/1"


def _row(v) -> np.ndarray:
    return np.asarray(v, dtype=float).reshape(1, -1)


def _cell(items, shape=None) -> np.ndarray:
    arr = np.empty(len(items), dtype=object)
    for k, s in enumerate(items):
        arr[k] = str(s)
    if shape is not None:
        arr = arr.reshape(shape)
    else:
        arr = arr.reshape(1, -1)
    return arr


def mat_variables(gains: Mapping) -> dict[str, object]:
    """The variables of the .mat export of a validated gain dictionary.

    Parameters
    ----------
    gains : mapping
        A gain dictionary that passed :func:`~fjr_opt.export.load_for_export`.

    Returns
    -------
    dict
        ``{name: value}`` ready for :func:`scipy.io.savemat`: layout
        :data:`MAT_LAYOUT` for a set-point document, :data:`MAT_TRACKING_LAYOUT`
        for a tracking one.
    """
    if law_kind(gains) == "tracking":
        return _tracking_variables(gains)
    f = flat_content(gains)
    ff = f["feedforward"]
    prem = f["premises"]
    r, m = len(f["rules"]), len(f["scheduled"])
    labels = [lab for labs, _ in f["rules"] for lab in labs]
    out: dict[str, object] = {
        "layout": MAT_LAYOUT,
        **_shared_variables(f),
        "integrator_preset": f["integrator_preset"],
        "premise_name": _cell([p["name"] for p in prem]),
        "premise_min": _row([p["min"] for p in prem]),
        "premise_max": _row([p["max"] for p in prem]),
        "premise_scheduled": _row([1.0 if p["scheduled"] else 0.0 for p in prem]),
        "premise_unit": _cell([p["unit"] for p in prem]),
        "premise_definition": _cell([p["definition"] for p in prem]),
        "spring_coefficients": _row(f["spring"] if f["spring"] is not None else []),
        "rule_premises": _cell(f["scheduled"]),
        "rule_vertex": _cell(labels, (r, m)),
        "rule_vertex_max": np.array([[1.0 if lab == "max" else 0.0 for lab in labs]
                                     for labs, _ in f["rules"]], dtype=float).reshape(r, m),
        "K": np.array([K for _, K in f["rules"]], dtype=float).reshape(r, len(f["states"])),
        "model_name": str(f["model"].get("name", "")),
        "model_sha256": str(f["model"].get("sha256", "")),
        "decay_rate": float("nan") if f["decay_rate"] is None else f["decay_rate"],
        "gainfile_json": json.dumps(dict(gains), sort_keys=True, allow_nan=False),
    }
    for c, v in ff.items():
        out[f"ff_{c}"] = _row(v)
    return out


def _objects(items) -> np.ndarray:
    """A 1 x n cell array of the given values (structs, when dicts)."""
    arr = np.empty((1, len(items)), dtype=object)
    for k, v in enumerate(items):
        arr[0, k] = v
    return arr


def _shared_variables(f: dict) -> dict:
    """The variables both laws' files have, from :func:`flat_content`."""
    return {
        "format": f["format"],
        "checksum": f["checksum"],
        "certificate_status": f["certificate_status"],
        "law": f["law"],
        "states": _cell(f["states"]),
        "state_units": _cell(f["state_units"]),
        "inputs": _cell(f["inputs"]),
        "cstate_names": _cell(f["cstate"]),
        "sample_time": f["sample_time"],
        "voltage_limit": f["voltage_limit"],
        "current_limit": f["current_limit"],
        "setpoints": _row(f["setpoints"]),
        "encoder_counts": f["encoder_counts"],
        "velocity_filter_cutoff": f["velocity_filter_cutoff"],
        "velocity_filter_a": f["velocity_filter_a"],
        "dither_frequency": f["dither_frequency"],
        "dither_amplitude_pp": f["dither_amplitude_pp"],
        "dither_waveform": f["dither_waveform"],
    }


def _tracking_variables(gains: Mapping) -> dict[str, object]:
    """The variables of the tracking law's .mat layout (:data:`MAT_TRACKING_LAYOUT`)."""
    f = tracking_content(gains)
    move: dict[str, dict] = {}
    for t in f["move_tables"]:
        move.setdefault(t["set"], {})[t["end"]] = {
            "payload": t["payload"], "theta_max": t["theta_max"], "delta_max": t["delta_max"],
            "theta_grid": _row(t["theta_grid"]), "u_grid": _row(t["u_grid"]),
            "T_a": np.asarray(t["T_a"], dtype=float), "T_c": np.asarray(t["T_c"], dtype=float)}
    bands = []
    for band in f["bands"]:
        prem = band["premises"]
        r, m = len(band["rules"]), len(band["scheduled"])
        bands.append({
            "payload": _row(band["payload"]),
            "decay_rate": float("nan") if band["decay_rate"] is None else band["decay_rate"],
            "premise_name": _cell([p["name"] for p in prem]),
            "premise_min": _row([p["min"] for p in prem]),
            "premise_max": _row([p["max"] for p in prem]),
            "premise_unit": _cell([p["unit"] for p in prem]),
            "premise_definition": _cell([p["definition"] for p in prem]),
            "rule_premises": _cell(band["scheduled"]),
            "rule_vertex": _cell([lab for labs, _ in band["rules"] for lab in labs], (r, m)),
            "rule_vertex_max": np.array([[1.0 if lab == "max" else 0.0 for lab in labs]
                                         for labs, _ in band["rules"]], dtype=float).reshape(r, m),
            "K": np.array([K for _, K in band["rules"]], dtype=float).reshape(r, len(f["states"])),
        })
    return {
        "layout": MAT_TRACKING_LAYOUT,
        "kind": f["kind"],
        **_shared_variables(f),
        "ref_names": _cell(f["ref"]),
        "feedback_budget": f["feedback_budget"],
        "feedforward_budget": _row([float("nan") if v is None else v for v in (f["v_budget"], f["i_budget"])]),
        "payload_range": _row(f["payload_range"]),
        "move_tolerance": f["move_tolerance"],
        "profile": f["profile"],
        "smoothstep": _row(f["smoothstep"]),
        "feedforward_model": f["feedforward_model"],
        "newton_steps": float(f["newton_steps"]),
        "parameter_names": _cell([n for n, _ in f["parameters"]]),
        "parameters": {n: v for n, v in f["parameters"]},
        "friction_sets": _cell([n for n, _ in f["frictions"]]),
        "friction": {n: _row(c) for n, c in f["frictions"]},
        "move": move,
        "band_payload": np.array([b["payload"] for b in f["bands"]], dtype=float).reshape(-1, 2),
        "bands": _objects(bands),
        "model_name": str(f["model"].get("name", "")),
        "model_sha256": str(f["model"].get("sha256", "")),
        "decay_rate": float("nan") if f["decay_rate"] is None else f["decay_rate"],
        "gainfile_json": json.dumps(dict(gains), sort_keys=True, allow_nan=False),
    }


def export_mat(gains: str | os.PathLike | Mapping, path: str | os.PathLike, *,
               allow_uncertified: bool = False) -> Path:
    """Write the MATLAB file of a gain file.

    Parameters
    ----------
    gains : str, PathLike or mapping
        The gain file (read and checked by
        :func:`~fjr_opt.export.load_for_export`) or its content.
    path : str or PathLike
        The ``.mat`` file to write (replaced atomically; missing directories are created).
    allow_uncertified : bool
        Export an uncertified stand-in (variable ``certificate_status`` says so).

    Returns
    -------
    Path

    Raises
    ------
    GainFileError
        Invalid or tampered gain file; nothing is written.
    CertificateError
        The certificate does not hold, or an uncertified stand-in without
        ``allow_uncertified``; nothing is written.
    ExportError
        ``path`` is a directory.
    OutputError
        The file cannot be written.
    """
    g = load_for_export(gains, allow_uncertified=allow_uncertified)
    buf = io.BytesIO()
    sio.savemat(buf, mat_variables(g), format="5", do_compression=True, oned_as="row")
    return atomic_write_bytes(Path(path), buf.getvalue())
