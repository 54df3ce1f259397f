"""OpenCV's own stereo calibration (the Python bindings, independent of flow)
on a folder of chessboard pairs, with the same detection settings and flags
as calibrate.stereo's defaults. Prints the RMS and the number of views."""
import glob
import json
import sys

import cv2
import numpy as np


def main(folder, left_pattern, right_pattern, cols, rows):
    lefts, rights = sorted(glob.glob(f"{folder}/{left_pattern}")), sorted(glob.glob(f"{folder}/{right_pattern}"))
    board = np.zeros((rows * cols, 3), np.float32)
    board[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 0.01)
    objects, points_l, points_r, size = [], [], [], None
    for l, r in zip(lefts, rights):
        views = []
        for path in (l, r):
            gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
            size = gray.shape[::-1]
            found, corners = cv2.findChessboardCorners(gray, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not found:
                break
            views.append(cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria))
        if len(views) == 2:
            objects.append(board)
            points_l.append(views[0])
            points_r.append(views[1])
    stereo_criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-5)
    rms, *_ = cv2.stereoCalibrate(objects, points_l, points_r, None, None, None, None, size, flags=0, criteria=stereo_criteria)
    print(json.dumps({"rms": rms, "views": len(objects), "opencv": cv2.__version__}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
