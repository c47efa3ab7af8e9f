#!/usr/bin/env bash
# Chunked SH probe bake for any farm that runs a shell command per task index (Deadline-style):
# task I of N bakes chunk I, and a job that depends on all of them merges (docs/farm.md).
#
#   bake_chunks.sh bake [INDEX]   bake one chunk: INDEX, else $TASK_INDEX (e.g. Deadline's <STARTFRAME>
#                                 over frames 0..N-1, or TASK_INDEX=$SLURM_ARRAY_TASK_ID)
#   bake_chunks.sh merge          merge the parts into $OUT (refuses if a chunk is missing or foreign)
#   bake_chunks.sh all            bake every chunk here, one after another, then merge (smoke test)
#
# Settings come from the environment, the same for every task:
#   SCENE      the .blend, on shared storage
#   OUT        the merged volume, e.g. /farm/probes/level.exr; the parts go to $OUT.parts/
#   CHUNKS     number of chunks N (tasks 0 .. N-1); the result does not depend on it
#   BAKE_ARGS  further bake options, split on spaces, e.g. "--volume Probes --samples 256"
#   SH_PROBES  how to start the add-on's command line (default: blender -b -c sh_probes;
#              with the bpy wheel: python -m sh_probes_addon)
set -euo pipefail

usage() { sed -n '2,16p' "$0" >&2; exit 2; }
: "${SCENE:?set SCENE to the .blend to bake}" "${OUT:?set OUT to the merged volume path}"
: "${CHUNKS:?set CHUNKS to the number of chunks}"
[[ "$CHUNKS" =~ ^[1-9][0-9]*$ ]] || { echo "bake_chunks.sh: CHUNKS must be a positive integer, got '$CHUNKS'" >&2; exit 2; }
read -r -a sh_probes <<< "${SH_PROBES:-blender -b -c sh_probes}"
read -r -a bake_args <<< "${BAKE_ARGS:-}"
parts_dir="$OUT.parts"

part_path() { printf '%s/chunk_%04d_of_%04d.exr' "$parts_dir" "$1" "$CHUNKS"; }

bake_chunk() {
    local index="$1"
    [[ "$index" =~ ^[0-9]+$ ]] && (( index < CHUNKS )) \
        || { echo "bake_chunks.sh: task index must be in 0..$((CHUNKS - 1)), got '$index'" >&2; exit 2; }
    mkdir -p "$parts_dir"
    # The part is written atomically: a task that is re-run, or runs twice, leaves the same file.
    "${sh_probes[@]}" bake "$SCENE" "${bake_args[@]}" --part "$index/$CHUNKS" --out "$(part_path "$index")"
}

merge_parts() {
    local parts=() index
    for (( index = 0; index < CHUNKS; index++ )); do
        # Pass only the parts that exist, so that the merge names any missing chunk itself.
        [[ -e "$(part_path "$index")" ]] && parts+=("$(part_path "$index")")
    done
    (( ${#parts[@]} > 0 )) || { echo "bake_chunks.sh: no parts in $parts_dir" >&2; exit 1; }
    "${sh_probes[@]}" merge "${parts[@]}" --out "$OUT"
}

case "${1:-}" in
    bake) bake_chunk "${2:-${TASK_INDEX:?give the chunk index as an argument or in TASK_INDEX}}" ;;
    merge) merge_parts ;;
    all) for (( i = 0; i < CHUNKS; i++ )); do bake_chunk "$i"; done; merge_parts ;;
    *) usage ;;
esac
