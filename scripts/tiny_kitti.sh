#!/usr/bin/env bash
# Builds a tiny KITTI raw tree from the samples in ../shared (three frames with improved ground
# truth, the real calibration, one previous frame) and its split file, for trying export-gt and
# eval without the data set. Usage: scripts/tiny_kitti.sh [OUT_DIR]   (default: tiny_kitti)
set -euo pipefail
out=${1:-tiny_kitti}
samples="$(dirname "$0")/../../shared/data/samples"
drive="2011_09_26/2011_09_26_drive_0001_sync"
mkdir -p "$out/$drive/image_02/data" "$out/$drive/proj_depth/groundtruth/image_02"
cp "$samples"/kitti_raw_calib/calib_*.txt "$out/2011_09_26/"
: > "$out/test_files.txt"
for f in 0000000005 0000000050 0000000100; do
  cp "$samples/kitti_depth_gt/rgb/$f.png" "$out/$drive/image_02/data/"
  cp "$samples/kitti_depth_gt/depth/$f.png" "$out/$drive/proj_depth/groundtruth/image_02/"
  echo "$drive $((10#$f)) l" >> "$out/test_files.txt"
done
# A previous frame for frame 50, so that it is matched (5 and 100 start their sequences).
cp "$samples/kitti_depth_gt/rgb/0000000005.png" "$out/$drive/image_02/data/0000000049.png"
echo "wrote $out (split: $out/test_files.txt)"
