#!/usr/bin/env bash
# The gallery of the README: for each domain, the paper's Fig. 5 (pose transfer on held-out subjects,
# coloured by the error against the generator's truth) and Fig. 6 (interpolating the shape code, then
# the pose code, from one held-out subject to another), drawn from trained models.
#
#   bash docs/gallery/make.sh SMAL_CK HUMANS_CK HANDS_CK FACES_CK
#
# Each argument is a warpshape-train checkpoint (or its run folder) of that domain; the README says
# which runs made the pictures shown. Existing pictures are replaced (the command names them).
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
    warpshape-render --checkpoint "$ck" --strip 6 -o "$here/$d-strip.png" --title "$d: interpolation between two held-out subjects"
done
