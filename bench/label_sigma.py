#!/usr/bin/env python3
"""The labels' error bars against the simulator's truth: does the true error lie within the predicted 1 sigma in
68 % of frames and within 2 sigma in 95 %?

    .venv/bin/python bench/label_sigma.py --seeds 10 --frames 36     # about 25 minutes on 2 cores

Per lab and seed: the calibration plans and a ``cube_sides`` session (``--frames``, every axis uniform over its
range) are acquired with the plans' draws and the simulator's noise seeded apart; ``calibrate camera``, ``calibrate
dome`` and ``calibrate board`` measure the lab, and ``label project`` labels the session with them. Each label's
error against ``truth/`` is split into the six pose components (rotation vector of R_label R_true^T in deg, and the
translation in mm, both in the X-ray source frame) and divided by the label's predicted 1-sigma of that component.
A calibration's error is one draw shared by all frames of a seed, so the coverage is pooled over seeds. A seed
whose draws put a calibration target out of the X-ray's view (the plan check refuses it) is skipped and named.

Labs: ``wide`` (the bundled one with a 1920x1080 camera, 88 deg across, k1 = -0.3), ``default`` (the bundled one)
and ``unlike`` (another camera and mounting, a 9x7 board printed 0.3 %
small in x and 0.4 % large in y bulging 1 mm, more optical noise and blur, less repeatable C-arm angles, a finer
CBCT). Prints one line per seed and one JSON object last: per lab, the share within 1 and 2 sigma per component,
the median ratio of the true ADD to the predicted one, and the predicted ADD per source (median).

``--by-source`` also tells which bar is too wide or too narrow: each seed's session is labeled again with one group
of calibrations replaced by the simulator's truth (the camera and the dome together, since the dome was solved
through that camera; the print; all three), and the change of the label is that group's true error, divided by
that group's predicted 1-sigma per component (``camera`` and ``dome``; ``board``; the rest, ``view`` and
``shape``): the RMS of those errors over the RMS of the 1-sigma is 1 where the group's bar is right
(``by_source_true_over_predicted``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from camera_cover import FISHEYE_CAMERA, WIDE_CAMERA, nominal_lab  # noqa: E402  (bench/camera_cover.py)
from label import uniform_plan  # noqa: E402  (bench/label.py)

from xray6d.acquire.run import acquire_session as acquire  # noqa: E402
from xray6d.calibration.rotations import matrix_to_rodrigues  # noqa: E402
from xray6d.errors import ConfigError  # noqa: E402
from xray6d.hardware.sim.knobs import load_knobs  # noqa: E402
from xray6d.labeling.project import label_session  # noqa: E402
from xray6d.labeling.uncertainty import COMPONENTS  # noqa: E402

FIXTURES = ROOT / "fixtures"


def _lab(folder: Path, name: str, seed: int) -> Path:
    """A lab file (and its knobs) under ``folder``: the bundled one, or one unlike it; returns its path."""
    folder.mkdir(parents=True, exist_ok=True)
    lab = yaml.safe_load((FIXTURES / "lab" / "default.yaml").read_text())
    lab["carm"] = str(FIXTURES / "carm" / "generic_ceiling.yaml")
    lab["board"] = str(FIXTURES / "boards" / "charuco_11x9_25mm.yaml")
    knobs = load_knobs(FIXTURES / "sim" / "default.yaml")
    if name == "unlike":
        lab["board"] = str(FIXTURES / "boards" / "charuco_9x7_25mm.yaml")
        lab["camera"] = {"K": [[1110.0, 0.0, 652.0], [0.0, 1110.0, 498.0], [0.0, 0.0, 1.0]],
                         "dist": [-0.17, 0.09, -0.0006, 0.0005, -0.01], "image_size": [1280, 1024]}
        lab["T_det_from_cam"] = {"translation_mm": [9.0, -186.0, -31.0], "rotation_deg": [-149.5, 1.4, 0.9]}
        # The 9x7 board is 225 x 175 mm: centred on the table origin as the 11x9 one is.
        lab["T_table_from_board"] = {"translation_mm": [-112.5, 87.5, 0.0], "rotation_deg": [180.0, 0.0, 0.0]}
        knobs = knobs.model_copy(update={
            "optical": knobs.optical.model_copy(update={"noise_sigma": 3.0, "blur_sigma_px": 0.8}),
            "carm": knobs.carm.model_copy(update={"angle_error_deg": 0.08, "encoder_noise_deg": 0.03}),
            "cbct": knobs.cbct.model_copy(update={"voxel_mm": 0.4, "volume_mm": 128.0}),
            "board": knobs.board.model_copy(update={"print_scale": 0.997, "print_scale_y": 1.004,
                                                    "flatness_mm": 1.0, "flatness_wavelength_mm": 300.0})})
    if name == "fisheye":
        # The bundled lab with a 105 deg fisheye (cv2.fisheye's model), calibrated with --model fisheye.
        lab["camera"] = FISHEYE_CAMERA
    if name == "wide":
        # The bundled lab with a 1920x1080 camera, 88 deg across and k1 = -0.3 (bench/camera_cover.py's).
        lab["camera"] = WIDE_CAMERA
    knobs = knobs.model_copy(update={"board": knobs.board.model_copy(update={"flatness_seed": seed})})
    (folder / "knobs.yaml").write_text(yaml.safe_dump(knobs.model_dump()))
    lab["knobs"] = str(folder / "knobs.yaml")
    (folder / "lab.yaml").write_text(yaml.safe_dump(lab))
    return folder / "lab.yaml"


def _plan(name: str, folder: Path, lab: Path, seed: int, camera_plan: str = "generated") -> Path:
    """A plan for ``lab``; the plate plan ``generated`` for its camera (acquire camera-plan) or ``hand``, the
    hand-laid one bundled before."""
    if name == "calib_camera" and camera_plan == "generated":
        # The plate plan is made for each lab's own camera, as a lab does (acquire camera-plan): the bundled one
        # reaches the bundled camera's corners only.
        from xray6d.acquire.camera_plan import best_camera_plan
        from xray6d.calibration.lab import load_lab
        from xray6d.calibration.targets import load_target

        plate = FIXTURES / "targets" / "circle_plate.yaml"
        # From the lab's nominal file (focal 2 %, distortion 20 %, mounting 1 deg off), run in the true lab.
        made = best_camera_plan(load_lab(nominal_lab(lab, folder)), load_target(plate), lab_ref=str(lab),
                                object_ref=str(plate), seed=11 + 1000 * seed)
        path = folder / f"{name}.yaml"
        path.write_text(yaml.safe_dump(made.plan))
        return path
    source = ROOT / "bench" / "plans" / "calib_camera_hand.yaml" if name == "calib_camera" else \
        FIXTURES / "plans" / f"{name}.yaml"
    plan = yaml.safe_load(source.read_text())
    plan["lab"] = str(lab)
    plan["object"] = str((FIXTURES / "plans" / plan["object"]).resolve())
    plan["seed"] = int(plan.get("seed", 0)) + 1000 * seed
    path = folder / f"{name}.yaml"
    path.write_text(yaml.safe_dump(plan))
    return path


class CalibrationRefused(Exception):
    """``calibrate`` exited 2: it refused the session (named in the message)."""


def _calibrate(*args) -> None:
    from typer.testing import CliRunner

    from xray6d.calibration.cli import app

    r = CliRunner().invoke(app, [str(a) for a in args])
    if r.exit_code == 2:
        raise CalibrationRefused(f"calibrate {args[0]}: {r.output.strip().splitlines()[-1]}")
    if r.exit_code != 0:
        raise RuntimeError(r.output)


#: ``--by-source``'s groups: which calibrations are replaced by truth, the sources whose 1-sigma bounds the group's
#: error, and whether that error is the label's change (False) or what is left with those calibrations true (True)
GROUPS = {"camera+dome": (("camera", "dome"), ("camera", "dome"), False), "board": (("board",), ("board",), False),
          "view+shape": (("camera", "dome", "board"), ("view", "shape"), True)}


def _errors(out: Path) -> dict[str, np.ndarray]:
    """Each labeled frame's error (6,) against truth, deg and mm in the source frame, from ``report.json``."""
    rep = json.loads((out / "report.json").read_text())
    return {f["frame"]: np.array(f["truth"]["z"]) * np.array(f["sigma"]["r_deg"] + f["sigma"]["t_mm"])
            for f in rep["frames"] if "truth" in f and "sigma" in f}


def _true_calib(calib: Path, out: Path, rig: dict, which: tuple[str, ...]) -> Path:
    """A copy of the calibration folder with the camera's K and distortion, the dome's T_det_from_cam and/or the
    print's scales (``which``) replaced by the simulator's truth; every covariance is kept."""
    import shutil

    shutil.copytree(calib, out)
    edits = {"camera": ("camera.yaml", lambda d: d.update(K=rig["camera"]["K"], dist=rig["camera"]["dist"])),
             "dome": ("dome.yaml", lambda d: d.update(T_det_from_cam=rig["T_det_from_cam"])),
             "board": ("board.yaml", lambda d: d.update(scale_x=float(rig["board_print_scale"][0]),
                                                        scale_y=float(rig["board_print_scale"][1])))}
    for name in which:
        file, edit = edits[name]
        data = yaml.safe_load((out / file).read_text())
        edit(data)
        (out / file).write_text(yaml.safe_dump(data))
    return out


def by_source_parts(work: Path, cube: Path, calib: Path, res, full: dict[str, np.ndarray],
                    jobs: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per group of :data:`GROUPS`, each frame's true error from it and its predicted 1-sigma, both (frames, 6), deg
    and mm; ``full``: each frame's error with the lab's own calibrations (:func:`_errors`)."""
    rig = json.loads((cube / "truth" / "rig.json").read_text())
    std = {r["frame"]: {k: np.array(v) for k, v in r["sigma"]["std_by_source"].items()}
           for r in res.records if "sigma" in r}
    out = {}
    for group, (truth, sources, left) in GROUPS.items():
        tag = group.replace("+", "-")
        other = _errors(label_session(cube, _true_calib(calib, work / f"calib-{tag}", rig, truth), work / f"ds-{tag}",
                                      jobs=jobs).out)
        parts, sds = [], []
        for f, e in full.items():
            if f in other:
                parts.append(other[f] if left else e - other[f])
                sds.append(np.sqrt(sum(std[f].get(k, np.zeros(6)) ** 2 for k in sources)))
        out[group] = (np.array(parts).reshape(-1, 6), np.array(sds).reshape(-1, 6))
    return out


def _ratio(parts: np.ndarray, sds: np.ndarray) -> np.ndarray:
    """(6,) RMS of the true errors over the RMS of their predicted 1-sigma: a ratio of the two, since a group's
    predicted 1-sigma of a component can be ~0 (an isotropic print error turns nothing)."""
    return np.sqrt(np.mean(parts ** 2, 0)) / np.maximum(np.sqrt(np.mean(sds ** 2, 0)), 1e-12)


def run_seed(work: Path, lab_name: str, seed: int, frames: int, jobs: int, camera_plan: str = "generated",
             by_source: bool = False) -> dict:
    """One lab and seed: calibrate, label, and each labeled frame's error in units of its predicted 1-sigma; with
    ``by_source``, also each group's part of it (:func:`by_source_parts`)."""
    lab = _lab(work / "lab", lab_name, seed)
    sessions = {n: acquire(_plan(n, work, lab, seed, camera_plan), work / n)
                for n in ("calib_camera", "calib_dome", "calib_board")}
    calib = work / "calib"
    _calibrate("camera", sessions["calib_camera"], "--out", calib / "camera.yaml",
               *(("--model", "fisheye") if lab_name == "fisheye" else ()))
    _calibrate("dome", sessions["calib_dome"], "--camera", calib / "camera.yaml", "--out", calib / "dome.yaml")
    _calibrate("board", sessions["calib_board"], "--camera", calib / "camera.yaml", "--out", calib / "board.yaml")
    cube = acquire(uniform_plan("cube_sides", work / "plans", frames, 11 + 1000 * seed, lab=lab), work / "cube")
    res = label_session(cube, calib, work / "ds", jobs=jobs)
    # report.json has each labeled frame's error against truth in units of its 1-sigma (truth.z) and the bar itself;
    # labeling.jsonl each source's 1-sigma per component.
    rep = json.loads((res.out / "report.json").read_text())
    frames = [f for f in rep["frames"] if "truth" in f and "sigma" in f]
    z = np.array([f["truth"]["z"] for f in frames])
    err = z * np.array([f["sigma"]["r_deg"] + f["sigma"]["t_mm"] for f in frames])
    add_true = np.array([f["truth"]["add_mm"] for f in frames])
    add_pred = np.array([f["sigma"]["add_mm"] for f in frames])
    by_source, std_src = {}, {}
    for f in frames:
        for k, v in f["sigma"]["by_source"].items():
            by_source.setdefault(k, []).append(v)
    for rec in res.records:
        for k, v in rec.get("sigma", {}).get("std_by_source", {}).items():
            std_src.setdefault(k, []).append(v)
    # The dome's own error in units of its 1-sigma, per component of (rotation vector, translation).
    rig = json.loads((cube / "truth" / "rig.json").read_text())
    dome = yaml.safe_load((calib / "dome.yaml").read_text())
    T, Tt = np.array(dome["T_det_from_cam"]), np.array(rig["T_det_from_cam"])
    dd = np.r_[matrix_to_rodrigues(T[:3, :3]) - matrix_to_rodrigues(Tt[:3, :3]), T[:3, 3] - Tt[:3, 3]]
    dome_z = dd / np.sqrt(np.diag(np.array(dome["cov"])))
    return {"z": z, "err": err, "add_true": add_true, "add_pred": add_pred,
            "source_parts": by_source_parts(work, cube, calib, res, dict(zip([f["frame"] for f in frames], err)),
                                            jobs) if by_source else {},
            "by_source": {k: float(np.median(v)) for k, v in by_source.items()},
            "rejected": len(res.records) - len(z), "dome_z": dome_z,
            "std_by_source": {k: np.median(v, axis=0) for k, v in std_src.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--frames", type=int, default=36, help="cube frames per seed")
    ap.add_argument("--labs", default="default,unlike")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--camera-plan", choices=("generated", "hand"), default="generated",
                    help="the plate plan: made for each lab's camera, or the hand-laid one bundled before")
    ap.add_argument("--by-source", action="store_true", help="also label each seed again with groups of "
                    "calibrations replaced by truth: each group's true error over its predicted 1-sigma")
    a = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in Path("/proc/cpuinfo").read_text().splitlines()
                if ln.startswith("model name")), "unknown")
    out = {"machine": cpu, "cores": os.cpu_count(), "seeds": a.seeds, "frames_per_seed": a.frames}
    for lab in a.labs.split(","):
        zs, ratio, sources, refused, parts = [], [], [], [], []
        seed = -1
        while len(zs) < a.seeds and seed < 2 * a.seeds:
            seed += 1
            with tempfile.TemporaryDirectory() as d:
                try:
                    r = run_seed(Path(d), lab, seed, a.frames, a.jobs, a.camera_plan, a.by_source)
                except (ConfigError, CalibrationRefused) as exc:
                    # A draw that puts a calibration target out of view, or a calibration the toolkit refuses
                    # (a lens fit that folds before the corners): the next seed.
                    print(json.dumps({"lab": lab, "seed": seed, "refused": str(exc)}), flush=True)
                    refused.append(seed)
                    continue
            zs.append(r["z"])
            ratio.append(r["add_true"] / r["add_pred"])
            sources.append(r["by_source"])
            parts.append(r["source_parts"])
            print(json.dumps({"lab": lab, "seed": seed, "frames": len(r["z"]), "rejected": r["rejected"],
                              "z_mean": np.round(r["z"].mean(0), 2).tolist(),
                              "within_1": np.round((abs(r["z"]) <= 1).mean(0), 2).tolist(),
                              "add_true_median": round(float(np.median(r["add_true"])), 4),
                              "add_true_p99": round(float(np.percentile(r["add_true"], 99)), 4),
                              "add_pred_median": round(float(np.median(r["add_pred"])), 4),
                              "by_source": {k: round(v, 4) for k, v in r["by_source"].items()},
                              "dome_z": np.round(r["dome_z"], 2).tolist(),
                              "std_by_source": {k: np.round(v, 4).tolist() for k, v in r["std_by_source"].items()},
                              "err_sd": np.round(np.std(r["err"], 0), 4).tolist(),
                              "err_mean": np.round(np.mean(r["err"], 0), 4).tolist(),
                              **({"by_source_true_over_predicted": {g: np.round(_ratio(*v), 2).tolist()
                                                                    for g, v in r["source_parts"].items()}}
                                 if a.by_source else {})}),
                  flush=True)
        Z = np.vstack(zs)
        out[lab] = {"frames": len(Z), "seeds": len(zs), "seeds_refused": refused,
                    "within_1_sigma": {c: round(float((abs(Z[:, k]) <= 1).mean()), 3) for k, c in enumerate(COMPONENTS)},
                    "within_2_sigma": {c: round(float((abs(Z[:, k]) <= 2).mean()), 3) for k, c in enumerate(COMPONENTS)},
                    "add_true_over_predicted_median": round(float(np.median(np.concatenate(ratio))), 3),
                    "predicted_add_mm_by_source": {k: round(float(np.median([s[k] for s in sources if k in s])), 4)
                                                   for k in sources[0]}}
        if a.by_source:
            ratio_g = {g: _ratio(np.vstack([p[g][0] for p in parts]), np.vstack([p[g][1] for p in parts]))
                       for g in GROUPS}
            out[lab]["by_source_true_over_predicted"] = {g: dict(zip(COMPONENTS, np.round(v, 3).tolist()))
                                                         for g, v in ratio_g.items()}
        print(json.dumps({lab: out[lab]}), flush=True)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
