"""The same calibration images give the same rig, bit for bit: twice in one process, and in separate processes
whose BLAS and OpenCV thread counts differ.

Without the BLAS pin in `calibrate_session` (CALIBRATION_BLAS_THREADS), OpenCV's stereoCalibrate, which solves
through the OpenBLAS bundled with cv2, gave extrinsics that differed by ~1e-10 between OMP_NUM_THREADS=1 and 2.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
import threadpoolctl

from pipeline.geometry import calibration as cal
from builders import synthetic_rig as syn

ROOT = Path(__file__).resolve().parents[1]
BOARD = syn.BoardSpec(8, 5, 0.045, origin_black=True)
CALIBRATE = ("import sys, cv2; cv2.setNumThreads(int(sys.argv[3])); "
             "from pipeline.geometry.calibration import calibrate_and_write; "
             "calibrate_and_write(sys.argv[1], 'calib_000', sys.argv[2])")


@pytest.fixture(scope="module")
def raw(tmp_path_factory):
    raw = tmp_path_factory.mktemp("calib_det") / "raw"
    syn.write_calibration_session(raw, "calib_000", syn.two_camera_rig(), BOARD, num_views=8, seed=3)
    return raw


def test_calibrating_the_same_images_twice_in_one_process_is_bit_identical(raw):
    first = cal.calibrate_session(raw, "calib_000")
    second = cal.calibrate_session(raw, "calib_000")
    assert first.rig.to_json() == second.rig.to_json()
    assert first.joint_refinement == second.joint_refinement


def test_opencv_thread_count_does_not_change_the_rig(raw):
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        one = cal.calibrate_session(raw, "calib_000").rig.to_json()
        cv2.setNumThreads(2)
        two = cal.calibrate_session(raw, "calib_000").rig.to_json()
    finally:
        cv2.setNumThreads(before)
    assert one == two


def test_separate_processes_with_other_thread_counts_write_the_same_rig_bytes(raw, tmp_path):
    """OMP/OpenBLAS threads 1 and 2, OpenCV threads 1 and 2: the written rig.json files are byte-identical."""
    outputs = []
    for threads in (1, 2):
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads),
               "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        out = tmp_path / f"rig_{threads}.json"
        subprocess.run([sys.executable, "-c", CALIBRATE, str(raw), str(out), str(threads)], env=env, check=True,
                       cwd=ROOT, timeout=300)
        outputs.append(out.read_bytes())
    assert outputs[0] == outputs[1]


def test_blas_is_back_to_its_own_thread_count_after_calibrating(raw):
    """The pin is a context: it does not leave the process's BLAS single-threaded."""
    before = [i["num_threads"] for i in threadpoolctl.threadpool_info()]
    cal.calibrate_session(raw, "calib_000", cal.CalibrationConfig(refine_jointly=False))
    assert [i["num_threads"] for i in threadpoolctl.threadpool_info()] == before
