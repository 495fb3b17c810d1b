#!/usr/bin/env bash
# The gallery of docs/results.md (the README shows two of its rows): for each domain, the paper's
# Fig. 5 (pose transfer on held-out subjects, coloured by the error against the generator's truth) and
# Fig. 6 (interpolating the shape code, then the pose code, from one held-out subject to another), drawn
# from trained models.
#
#   bash docs/gallery/make.sh SMAL_CK HUMANS_CK HANDS_CK FACES_CK
#
# Each argument is a warpshape-train checkpoint (or its run folder) of that domain; docs/results.md
# says which runs made the pictures shown. The pictures of this folder are replaced (they are what the
# script makes); each is stored with a 128-colour palette, which keeps it small for the repository.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
if [ "$#" -ne 4 ]; then
    echo "usage: bash docs/gallery/make.sh SMAL_CK HUMANS_CK HANDS_CK FACES_CK" >&2
    exit 2
fi
domains=(smal humans hands faces)
checkpoints=("$@")
for i in 0 1 2 3; do
    d=${domains[$i]}
    ck=${checkpoints[$i]}
    rm -f "$here/$d-grid.png" "$here/$d-strip.png"
    warpshape-render --checkpoint "$ck" --grid 4 -o "$here/$d-grid.png" --title "$d: pose transfer on held-out subjects"
    if [ "$d" = faces ]; then
        # an extrapolation fold's model: every subject trained on (one expression class held out), and a
        # faces test split has one subject, so the strip goes from one subject of all to another
        warpshape-render --checkpoint "$ck" --split all --strip 6 -o "$here/$d-strip.png" --title "$d: from one subject to another"
    else
        warpshape-render --checkpoint "$ck" --strip 6 -o "$here/$d-strip.png" --title "$d: from one held-out subject to another"
    fi
done
python - "$here" <<'PY'
import sys
from pathlib import Path

from PIL import Image  # matplotlib's own dependency

for png in sorted(Path(sys.argv[1]).glob("*-*.png")):
    Image.open(png).convert("RGB").quantize(128, method=Image.Quantize.MEDIANCUT,
                                            dither=Image.Dither.NONE).save(png, optimize=True)
    print(png, png.stat().st_size // 1024, "KiB")
PY
