#!/usr/bin/env bash
# Fetches the EuRoC MAV sequences the missions in missions/euroc_*.yaml replay (Burri et al.,
# "The EuRoC micro aerial vehicle datasets", IJRR 2016; research use, cite the paper) into
# datasets/euroc/<SEQUENCE>/mav0. Several GB; not run by setup.sh or CI.
# Usage: sitl/fetch_euroc.sh [MH_01_easy V1_01_easy V2_01_easy ...]
set -euo pipefail
cd "$(dirname "$0")/.."
# The ASL server's historical layout; if it moved, download the ASL zips by hand from the
# dataset's page and unzip them into datasets/euroc/<SEQUENCE>/.
BASE="${EUROC_BASE_URL:-http://robotics.ethz.ch/~asl-datasets/ijrr_euroc_mav_dataset}"
sequences=("$@")
[ ${#sequences[@]} -gt 0 ] || sequences=(MH_01_easy V1_01_easy V2_01_easy)
for seq in "${sequences[@]}"; do
  case "$seq" in
    MH_*) room=machine_hall ;;
    V1_*) room=vicon_room1 ;;
    V2_*) room=vicon_room2 ;;
    *) echo "unknown EuRoC sequence $seq (expected MH_xx_*, V1_xx_*, V2_xx_*)" >&2; exit 2 ;;
  esac
  dest="datasets/euroc/$seq"
  if [ -f "$dest/mav0/cam1/data.csv" ]; then echo "$seq: present in $dest"; continue; fi
  mkdir -p "$dest"
  echo "$seq: downloading $BASE/$room/$seq/$seq.zip"
  curl -fL --progress-bar -o "$dest/$seq.zip" "$BASE/$room/$seq/$seq.zip"
  unzip -q "$dest/$seq.zip" -d "$dest"
  rm "$dest/$seq.zip"
  echo "$seq: ready in $dest"
done
