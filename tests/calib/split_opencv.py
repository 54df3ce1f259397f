"""Splits a stereo calibration into the two files OpenCV's stereo_calib
sample writes (with OpenCV's own FileStorage): intrinsics.yml (M1 D1 M2 D2)
and extrinsics.yml (R T R1 R2 P1 P2 Q), neither with the image size.

    split_opencv.py CALIBRATION.yaml OUT_DIR"""
import sys
from pathlib import Path

import cv2


def main(source, out_dir):
    fs = cv2.FileStorage(source, cv2.FILE_STORAGE_READ)
    for name, keys in (("intrinsics.yml", "M1 D1 M2 D2"), ("extrinsics.yml", "R T R1 R2 P1 P2 Q")):
        out = cv2.FileStorage(str(Path(out_dir) / name), cv2.FILE_STORAGE_WRITE)
        for key in keys.split():
            out.write(key, fs.getNode(key).mat())
        out.release()


if __name__ == "__main__":
    main(*sys.argv[1:3])
