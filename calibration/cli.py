"""``calibrate``: camera intrinsics, the camera-to-detector transform, the board's print and the X-ray's projection
per C-arm pose from calibration sessions (DESIGN §7, §10).

Every command reads a session folder as ``acquire run`` writes it (plan.yaml, frames.jsonl, optical/, xray/, ct/)
and writes one YAML result; nothing is written when the input or the result fails a check (exit 2, one line).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import typer
import yaml

from xray6d.atomic import atomic_open, remove_temporaries, write_bytes_atomic
from xray6d.cli_errors import error_line, exits_2_on_bad_input, make_app, progress, progress_done, run_app
from xray6d.config import yaml_load
from xray6d.errors import ConfigError
from xray6d.png import read_gray

app = make_app("Calibrate the detector camera (intrinsics), its mounting on the detector (dome), the board's "
               "print (board) and the X-ray's projection per C-arm pose (xray).", no_args_is_help=True)


@app.callback()
def _root() -> None:
    """Calibrate the detector camera (intrinsics), its mounting on the detector (dome), the board's print (board)
    and the X-ray's projection per C-arm pose (xray)."""


def _session(folder: Path) -> tuple[dict, list[dict]]:
    """(resolved plan, ok journal records) of a session folder: one record per frame, the last journaled (a frame
    redone by a verifying resume has two). Parsed here rather than by ``acquire.session``, which calibration may
    not import (docs/design.md §1)."""
    for name in ("plan.yaml", "frames.jsonl"):
        if not (folder / name).is_file():
            raise ConfigError(folder, name, "not a session folder (run acquire run first)")
    try:
        plan = yaml_load((folder / "plan.yaml").read_text())
        lines = (folder / "frames.jsonl").read_text().splitlines()
    except (UnicodeDecodeError, yaml.YAMLError):
        raise ConfigError(folder, "plan.yaml/frames.jsonl", "not a session written by acquire run") from None
    if not isinstance(plan, dict):
        raise ConfigError(folder / "plan.yaml", "<root>", "not a resolved plan")
    last: dict[str, dict] = {}
    for i, line in enumerate(lines):
        try:
            r = json.loads(line)
            if not isinstance(r, dict) or "frame" not in r:
                raise ValueError
        except ValueError:
            if i == len(lines) - 1:
                continue  # a torn last line (a killed run): that frame is not done
            raise ConfigError(folder / "frames.jsonl", f"line {i + 1}", "not a JSON frame record") from None
        last[str(r["frame"])] = r
    records = [r for r in last.values() if r.get("status") == "ok"]
    if not records:
        raise ConfigError(folder / "frames.jsonl", "<file>", "no frame with status ok")
    return plan, records


def _progress(done: int, total: int, t0: float, what: str) -> None:
    rate = done / max(time.monotonic() - t0, 1e-9)
    progress(f"  {what} {done}/{total} ({rate:.1f}/s)")
    if done == total:
        progress_done()


def _optical_views(session: Path, records: list[dict], unreadable: list[dict], what: str):
    """(record, path, gray image) of each optical view that can be read, with progress after each is used; a view
    that cannot be read is named on stderr and recorded in ``unreadable`` (view, status, file, why)."""
    t0 = time.monotonic()
    for n, r in enumerate(records):
        path = session / r["files"]["optical"]
        img, why = read_gray(path)
        if img is None:
            error_line(why, "view left out")
            unreadable.append({"view": r["frame"], "status": "unreadable", "file": str(path), "why": why})
            continue
        yield r, path, img
        _progress(n + 1, len(records), t0, what)


def _camera_views(session: Path, records: list[dict], cam, camera_file: Path, unreadable: list[dict], what: str):
    """(record, gray image) of each readable optical view (:func:`_optical_views`), for a calibration that takes
    the camera from ``camera_file``: an image of another size than the camera's is an error for the whole session."""
    for r, path, img in _optical_views(session, records, unreadable, what):
        if (img.shape[1], img.shape[0]) != cam.image_size:
            raise ConfigError(camera_file, "image_size", f"{list(cam.image_size)}, but {path} is "
                              f"{img.shape[1]}x{img.shape[0]}: this camera.yaml is for another camera or mode")
        yield r, img


def _dump(path: Path, data: dict) -> None:
    write_bytes_atomic(path, yaml.safe_dump(data, sort_keys=False, default_flow_style=None).encode())


@app.command(short_help="Camera intrinsics from a plate session.")
@exits_2_on_bad_input
def camera(session: Path = typer.Argument(..., help="Session folder of a plate plan (the bundled "
                                                "calib_camera plan)."),
           out: Path = typer.Option(..., "--out", help="camera.yaml to write; the residual plot goes beside it."),
           target: str = typer.Option("circles", help="circles: the plan's circle plate; charuco: the lab's board."),
           model: str = typer.Option("standard", help="Lens model: standard (k1 k2 p1 p2 k3), rational (+ k4 k5 "
                                     "k6: wide lenses), thin-prism (+ s1-s4), tilted (+ the sensor's tilt), "
                                     "fisheye (cv2.fisheye's k1-k4: lenses near 180 deg)."),
           min_views: int = typer.Option(8, min=3, help="Fewest usable views to accept.")):
    """Intrinsics and distortion from the optical views of a session (cv2.calibrateCameraExtended).

    Views where the target is not found, comes back flipped, or is an outlier are listed in the result, not used.
    camera.yaml's coverage says where the image has points and how uncertain the model is across it; where part of
    the image is not covered (a corner without points, the model extrapolating), one line on stderr says so and
    what to do: acquire a plate plan made for this camera (acquire camera-plan) and calibrate again.

    Examples:

        acquire run --plan calib_camera.yaml --out sessions/calib-camera

        calibrate camera sessions/calib-camera --out calib/camera.yaml
    """
    from xray6d.calibration.detect import detect_charuco, detect_circle_grid
    from xray6d.calibration.intrinsics import ViewRecord, calibrate_views, plot_residuals
    from xray6d.calibration.lab import load_lab
    from xray6d.calibration.targets import CirclePlate, load_target

    from xray6d.calibration.intrinsics import MODELS

    if target not in ("circles", "charuco"):
        raise ConfigError(None, "--target", f"{target!r}; allowed: circles, charuco")
    if model not in MODELS:
        raise ConfigError(None, "--model", f"{model!r}; allowed: {', '.join(MODELS)}")
    plan, records = _session(session)
    if target == "circles":
        plate = load_target(plan["object"])
        if not isinstance(plate, CirclePlate):
            raise ConfigError(session / "plan.yaml", "object", f"{plate.name} is not a circle plate; use a plate "
                              "session or --target charuco")
        detect = lambda img: detect_circle_grid(img, plate)  # noqa: E731
        radius, label = plate.spec.diameter_mm / 2, plate.name
    else:
        board = load_lab(plan["lab"]).board
        detect = lambda img: detect_charuco(img, board)  # noqa: E731
        radius, label = None, board.name
    names, obj, img_pts, rejected, unreadable = [], [], [], [], []
    size = None
    for r, path, img in _optical_views(session, records, unreadable, "views"):
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            raise ConfigError(path, "<image>", f"{img.shape[1]}x{img.shape[0]} pixels, but earlier views are "
                              f"{size[0]}x{size[1]}: one calibration is for one camera mode")
        d = detect(img)
        if d.status == "found":
            names.append(r["frame"])
            obj.append(d.object_points)
            img_pts.append(d.image_points)
        else:
            rejected.append(ViewRecord(r["frame"], d.status))
    rejected += [ViewRecord(u["view"], "unreadable") for u in unreadable]
    cal = calibrate_views(names, obj, img_pts, size, circle_radius_mm=radius, min_views=min_views, target=label,
                          rejected=rejected, model=model)
    out.parent.mkdir(parents=True, exist_ok=True)
    plot = out.with_name(out.stem + "_residuals.png")
    for f in (out, plot):
        remove_temporaries(f)  # what a killed run left
    # The plot is drawn into a temporary named as atomic_open names its own, so that the next run cleans it too.
    with atomic_open(plot) as fh:
        plot_residuals(cal, fh)
    _dump(out, cal.to_dict(str(session)))
    bad = [v for v in cal.views if v.status != "used"]
    typer.echo(f"{out}: {len(cal.views_used)} views used, RMS {cal.rms_px:.4f} px; fx {cal.K[0, 0]:.3f} "
               f"fy {cal.K[1, 1]:.3f} cx {cal.K[0, 2]:.3f} cy {cal.K[1, 2]:.3f} (+-{cal.std['fx']:.3f}, "
               f"{cal.std['cx']:.3f} px)")
    if bad:
        typer.echo("  rejected: " + ", ".join(f"{v.name} ({v.status})" for v in bad))
    c = cal.coverage
    sig = c.get("sigma_px", {})
    typer.echo(f"  coverage: points in {100 * c['image']:.0f} % of the image, corners without points: "
               f"{', '.join(c['corners_uncovered']) or 'none'}; model 1-sigma {sig.get('median', float('nan')):.3f} px "
               f"median, {sig.get('max', float('nan')):.3f} px at worst")
    if not c["covered"]:
        error_line(f"{out}: the calibration does not cover the image: {c['advice']}", "warning")
    typer.echo(f"  residual plot: {plot}")


@app.command(short_help="The camera on the detector, from the dome.")
@exits_2_on_bad_input
def dome(session: Path = typer.Argument(..., help="Session folder of a dome plan (the bundled "
                                              "calib_dome plan: 50 views; calib_dome_quick: 18)."),
         camera_file: Path = typer.Option(..., "--camera", help="camera.yaml from calibrate camera."),
         out: Path = typer.Option(..., "--out", help="dome.yaml to write."),
         gate_mm: float = typer.Option(0.3, help="Refuse a result whose RMS ray residual exceeds this (mm)."),
         gate_px: float = typer.Option(0.6, help="Refuse a result whose reprojection RMS exceeds this (px).")):
    """T_det_from_cam from the session's CBCT of the dome and its optical views, matched without being told which
    cylinder is which, solved jointly over all views with the C-arm's reported angles, SID and table position.

    Examples:

        acquire run --plan calib_dome.yaml --out sessions/calib-dome

        calibrate dome sessions/calib-dome --camera calib/camera.yaml --out calib/dome.yaml
    """
    from xray6d.calibration.detect import detect_bright_ends
    from xray6d.calibration.dome import calibrate_dome
    from xray6d.calibration.results import load_camera

    plan, records = _session(session)
    cam = load_camera(camera_file)
    d = _dome_session(session, plan)
    target, vol, cyl, table = d.target, d.vol, d.cylinders, d.table
    views, unreadable = [], []
    for r, img in _camera_views(session, records, cam, camera_file, unreadable, "views"):
        views.append((r["frame"], detect_bright_ends(img), d.view_state(r)))
    res = calibrate_dome(cyl, vol.T_iso_from_patient, np.array(table, float), views, cam, d.carm,
                         gate_residual_mm=gate_mm, gate_rms_px=gate_px,
                         end_radius_mm=target.spec.cylinder_diameter_mm / 2,
                         sphere_radius_mm=target.spec.sphere_radius_mm)
    used = [m.name for m in res.views if m.status == "used"]
    data = {"T_det_from_cam": np.round(res.T_det_from_cam, 9).tolist(), "residual_mm": round(res.residual_mm, 5),
            "rms_px": round(res.rms_px, 5), "std_mm": [round(v, 5) for v in res.std_mm],
            "std_deg": [round(v, 6) for v in res.std_deg],
            "cov": [[float(f"{v:.6g}") for v in row] for row in res.cov],
            "d_intrinsics": [[float(f"{v:.6g}") for v in row] for row in res.d_intrinsics], "cylinders": res.cylinders,
            "ct_fit": cyl.fit, "session": str(session),
            "camera": str(camera_file), "views_used": used,
            "per_view": res.per_view + [{"view": m.name, "status": m.status, "detections": m.detections}
                                        for m in res.views if m.status != "used"] + unreadable}
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)  # what a killed run left
    _dump(out, data)
    typer.echo(f"{out}: {len(used)} of {len(res.views) + len(unreadable)} views, {res.cylinders} cylinders; residual "
               f"{res.residual_mm:.4f} mm RMS ({res.rms_px:.3f} px); 1-sigma {np.round(res.std_mm, 4).tolist()} mm, "
               f"{np.round(res.std_deg, 5).tolist()} deg")


@app.command(short_help="The X-ray projection per C-arm pose (flex), from the dome.")
@exits_2_on_bad_input
def xray(session: Path = typer.Argument(..., help="Session folder of a dome plan with X-ray exposures over the "
                                              "angles to be labeled (the bundled calib_xray plan)."),
         out: Path = typer.Option(..., "--out", help="xray.yaml to write; put it in the calibration folder, where "
                                                     "label project --calib finds it."),
         gate_px: float = typer.Option(0.6, help="Leave out a view whose cylinders' RMS residual exceeds this (px)."),
         axial_sigma: float = typer.Option(0.5, "--axial-sigma", min=0.01, help="1-sigma (mm) assumed for the "
                                           "focal spot's offset along the beam, which the dome cannot measure; the "
                                           "labels' error bars carry it."),
         min_views: int = typer.Option(6, min=3, help="Fewest measured views to accept.")):
    """Where the focal spot really is at each C-arm pose, against the detector, from the dome's X-ray views.

    A C-arm flexes as it turns: the focal spot moves by millimetres against the detector, so the header's SID,
    spacing and principal point project pixels off. Each X-ray view of the dome (its cylinders found in the
    session's CBCT, carried into the view through the C-arm model) measures the source's lateral offset to a few
    hundredths of a mm; the views make a table over the angles rx and ry that label project interpolates. The
    axial offset (a shorter or longer SID) changes the dome's magnification too little to measure (the dome is
    110 mm across at ~700 mm from the source): it stays the header's, and each label's error bar carries
    --axial-sigma for it. Where the header's geometry fits the dome as well as the measured one, the C-arm does not
    flex measurably, and a line says that label project is better off without xray.yaml.

    Examples:

        acquire run --plan calib_xray.yaml --out sessions/calib-xray

        calibrate xray sessions/calib-xray --out calib/xray.yaml
    """
    from xray6d.calibration.dicomfile import DicomReadError, read_xray_frame
    from xray6d.calibration.xray_flex import XrayTable, calibrate_views
    from xray6d.errors import DicomGeometryError

    plan, records = _session(session)
    d = _dome_session(session, plan)
    views, unreadable = [], []
    for r in records:
        if "xray" not in r.get("files", {}):
            continue
        path = session / r["files"]["xray"]
        try:
            frame = read_xray_frame(path)
        except (DicomGeometryError, DicomReadError) as exc:
            error_line(str(exc), "view left out")
            unreadable.append({"view": r["frame"], "status": "unreadable", "file": str(path), "why": str(exc)})
            continue
        views.append((r["frame"], d.view_state(r), frame.xray, frame.stored))
    if not views:
        raise ConfigError(session / "frames.jsonl", "files.xray", "no X-ray frame in this session: the plan must "
                          "expose at every pose (the bundled calib_xray plan does)")
    t0 = time.monotonic()
    done, left = calibrate_views(d.cylinders, d.vol.T_iso_from_patient, np.array(d.table, float), views, d.carm,
                                 d.target.spec.cylinder_diameter_mm / 2,
                                 progress=lambda d, n: _progress(d, n, t0, "X-ray views"), axial_prior_mm=axial_sigma)
    for v in [v for v in done if v.rms_px > gate_px]:
        done.remove(v)
        left.append({"view": v.view, "status": "left out", "why": f"cylinders' RMS {v.rms_px:.3f} px over "
                     f"--gate-px {gate_px}"})
    if len(done) < min_views:
        why = "; ".join(f"{d['view']}: {d.get('why', d['status'])}" for d in left[:4])
        raise ConfigError(session, "xray/", f"only {len(done)} of {len(views)} X-ray views measured (--min-views "
                          f"{min_views}){': ' + why if why else ''}")
    records_out = [v.record() for v in done]
    tab = XrayTable.from_views(records_out, str(out))
    off = np.array([v.offset_mm for v in done])
    sd = np.array([np.sqrt(np.diag(v.cov_mm2))[:2] for v in done])  # the lateral part's
    data = {"kind": "source offset per C-arm pose",
            "frame": "detector axes: x along columns, y along rows, z along the central ray towards the detector; mm",
            "axial": f"not measured (the dome's magnification barely changes with it): 0, the header's SID, with "
                     f"a 1-sigma of {axial_sigma:g} mm",
            "interpolation": "linear over (rx, ry) on the Delaunay triangulation of the poses; none outside them",
            "range_deg": tab.range_deg, "session": str(session),
            "summary": {"views": len(done), "offset_mm_max": round(float(np.linalg.norm(off[:, :2], axis=1).max()), 4),
                        "sigma_mm_median": round(float(np.median(sd)), 5),
                        "rms_px_median": round(float(np.median([v.rms_px for v in done])), 4),
                        "header_rms_px_median": round(float(np.median([v.header_rms_px for v in done])), 3)},
            "views": records_out, "left_out": left + unreadable}
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)
    _dump(out, data)
    s = data["summary"]
    if s["header_rms_px_median"] < 1.5 * s["rms_px_median"]:
        error_line(f"the header's geometry fits the dome about as well as the measured one "
                   f"({s['header_rms_px_median']:.2f} against {s['rms_px_median']:.2f} px RMS): this C-arm does not "
                   f"flex measurably, and labels would take on the measurement's noise ({s['sigma_mm_median']:.3f} "
                   f"mm); keep {out} out of label project's --calib folder", "warning")
    (rx0, rx1), (ry0, ry1) = tab.range_deg["rx"], tab.range_deg["ry"]
    typer.echo(f"{out}: {len(done)} of {len(views) + len(unreadable)} views over rx {rx0:.0f} to {rx1:.0f}, ry "
               f"{ry0:.0f} to {ry1:.0f} deg; source offset up to {s['offset_mm_max']:.2f} mm (1-sigma median "
               f"{s['sigma_mm_median']:.3f} mm); cylinders {s['rms_px_median']:.3f} px RMS, "
               f"{s['header_rms_px_median']:.2f} px with the header's geometry")


@dataclass(frozen=True)
class _DomeSession:
    """What ``calibrate dome`` and ``calibrate xray`` read of a dome session: the dome, the lab's C-arm model, the
    CBCT and the cylinders found in it, the table position at the scan (mm) and the one commanded for it."""

    target: object
    carm: object
    vol: object
    cylinders: object
    table: tuple
    scan_goal: list

    def view_state(self, record: dict) -> dict:
        """A view's reported state, its table put back at the CBCT's where it was not commanded since: the rig
        does not re-send an unchanged target, so the dome has not moved, and a read-back difference is encoder
        noise that would shift the whole view."""
        state = dict(record["readback"])
        if [record.get("commanded", {}).get(a) for a in ("tx", "ty", "tz")] == self.scan_goal:
            state.update(zip(("tx", "ty", "tz"), self.table))
        return state


def _dome_session(session: Path, plan: dict) -> _DomeSession:
    """:class:`_DomeSession` of ``session``; exit 2 where its object is no dome or it has no CBCT."""
    from xray6d.calibration.ct import read_ct_series
    from xray6d.calibration.dome import fit_dome_ct, segment_cylinders
    from xray6d.calibration.lab import load_lab
    from xray6d.calibration.targets import Dome, load_target

    target = load_target(plan["object"])
    if not isinstance(target, Dome):
        raise ConfigError(session / "plan.yaml", "object", f"{target.name} is not a calibration dome")
    carm = load_lab(plan["lab"]).carm
    ct_folder = session / "ct"
    if not (ct_folder / "cbct.json").is_file():
        raise ConfigError(session, "ct/", "no CBCT series in this session; run a plan with a cbct: section")
    vol = read_ct_series(ct_folder)
    scan = json.loads((ct_folder / "cbct.json").read_text())
    table = vol.table_mm
    if table is None:
        rb = scan["readback"]
        table = (rb["tx"], rb["ty"], rb["tz"])
    cylinders = fit_dome_ct(vol, target.spec, segment_cylinders(vol, target.spec))
    return _DomeSession(target, carm, vol, cylinders, tuple(table),
                        [scan.get("commanded", {}).get(a) for a in ("tx", "ty", "tz")])


@app.command(short_help="The board's print scale, from table moves.")
@exits_2_on_bad_input
def board(session: Path = typer.Argument(..., help="Session folder of a board plan (the bundled calib_board plan: "
                                             "the C-arm still, the table moved about)."),
          camera_file: Path = typer.Option(..., "--camera", help="camera.yaml from calibrate camera."),
          out: Path = typer.Option(..., "--out", help="board.yaml to write: the board file with its measured "
                                                      "scale_x and scale_y; put it in the calibration folder, where "
                                                      "label project --calib finds it."),
          board_file: Optional[Path] = typer.Option(None, "--board", help="The board file the print was made from "
                                                    "(a file or a bundled board's name); default: the lab's.")):
    """The print scale of the board along its x and y, measured from the session's table moves.

    The table's read-back says how far it carried the board; the camera, still on the C-arm's detector, sees how
    far the corners moved. A print at the wrong scale would move by the wrong amount, so the fit of the scales
    (with the board's pose and the table's axes) to every view measures them to about 0.01 %, each with its
    1-sigma. A steel rule reads a print to ~0.1 %.

    Examples:

        acquire run --plan calib_board.yaml --out sessions/calib-board

        calibrate board sessions/calib-board --camera calib/camera.yaml --out calib/board.yaml
    """
    from xray6d.calibration.board_print import BoardView, fit_print_scale, measured_board
    from xray6d.calibration.charuco import load_board
    from xray6d.calibration.detect import charuco_corners, charuco_detector
    from xray6d.calibration.lab import load_lab
    from xray6d.calibration.results import load_camera
    from xray6d.resources import resolve

    plan, records = _session(session)
    cam = load_camera(camera_file)
    spec = load_board(resolve(board_file, "boards", "--board")) if board_file is not None \
        else load_lab(plan["lab"]).board
    moving = [a for a in ("rx", "ry", "rz", "sid") if len({_first(r, a) for r in records}) > 1]
    if moving:
        raise ConfigError(session / "plan.yaml", "grid", f"the C-arm moved ({', '.join(moving)} vary): the "
                          "camera on its detector must stay still while the table moves the board "
                          "(the bundled calib_board plan)")
    detector = charuco_detector(spec, cam.K, cam.detector_dist)
    views, unreadable = [], []
    for r, img in _camera_views(session, records, cam, camera_file, unreadable, "views"):
        uv, ids = charuco_corners(detector, img)
        rb = r["readback"]
        views.append(BoardView(r["frame"], uv, ids, np.array([rb["tx"], rb["ty"], rb["tz"]], float)))
    try:
        fit = fit_print_scale(views, spec, cam)
    except ValueError as exc:
        raise ConfigError(session, "views", str(exc)) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)  # what a killed run left
    _dump(out, measured_board(spec, fit, str(session), unreadable))
    (sx, sy), (ex, ey) = fit.scale, fit.std
    typer.echo(f"{out}: print scale x {sx:.5f} +- {ex:.5f}, y {sy:.5f} +- {ey:.5f} ({100 * (sx - 1):+.3f} %, "
               f"{100 * (sy - 1):+.3f} %); {len(fit.views)} views, {fit.corners} corners, RMS {fit.rms_px:.3f} px; "
               f"table travel {fit.travel_mm[0]:.0f} x {fit.travel_mm[1]:.0f} mm")


def _first(record: dict, axis: str):
    """The commanded value of ``axis`` in a frame record, rounded as the plan's grid gives it."""
    v = record.get("commanded", {}).get(axis)
    return None if v is None else round(float(v), 6)


def main() -> None:
    run_app(app)


if __name__ == "__main__":
    main()
