#!/bin/bash
# Follow a `bench/pending.sh` queue from a later call on the same machine: print what is new in
# its results since the last call (queue events, every evaluation row, final policies, errors),
# until MARKER appears in queue.log or SECONDS have passed, then copy the finished text results
# into $OUT (when set), so a call cut off by its time limit still returns what was done.
#
#     bash bench/collect.sh SECONDS "end mm_train_chunk0" [RESULTS_DIR]   # default runs/pending-<UTC date>
#
# Name RESULTS_DIR (here and to pending.sh) when the calls may straddle midnight UTC: the
# default follows each call's own date.
#
# A device call is limited to 10 minutes and its output to its last 12,000 characters: the
# queue runs under `setsid` (pending.sh's header), and each call of the warm machine runs this
# with SECONDS under the call's limit. Lines already printed are not printed again (their
# counts are kept in RESULTS_DIR/.seen/).
set -u
wait_s=${1:?seconds to follow}
marker=${2:?a queue.log marker to stop at, e.g. "end mm_train_chunk0" or "all done"}
cd "$(dirname "$0")/.."
R=${3:-runs/pending-$(date -u +%Y%m%d)}
mkdir -p "$R/.seen"
pattern='eval_success|final policy|ended in a|reached_90|init .*compile|Error|error:|Traceback|Killed|out of memory|RESOURCE_EXHAUSTED'

new_lines() {  # new_lines FILE TAG: the lines of FILE not printed before, matching $pattern (all of queue.log)
    local f=$1 tag=$2 key seen
    key=$(echo "$f" | tr '/' '_')
    seen=$(cat "$R/.seen/$key" 2>/dev/null || echo 0)
    local total
    total=$(wc -l < "$f")
    [ "$total" -gt "$seen" ] || return 0
    if [ "$tag" = queue ]; then
        tail -n +"$((seen + 1))" "$f" | head -n "$((total - seen))"
    else
        tail -n +"$((seen + 1))" "$f" | head -n "$((total - seen))" | grep -aE "$pattern" | cut -c1-400 | sed "s|^|$tag: |"
    fi
    echo "$total" > "$R/.seen/$key"
}

t0=$(date +%s)
while :; do
    [ -f "$R/queue.log" ] && new_lines "$R/queue.log" queue
    for f in "$R"/*/log.txt "$R"/*/seed*/log.txt; do
        [ -f "$f" ] || continue
        tag=${f#"$R"/}
        new_lines "$f" "${tag%/log.txt}"
    done
    grep -qF "$marker" "$R/queue.log" 2>/dev/null && break
    [ $(( $(date +%s) - t0 )) -ge "$wait_s" ] && { echo "[collect] $marker not yet after ${wait_s} s"; break; }
    sleep 10
done
if [ -n "${OUT:-}" ]; then
    # The text results only (queue.log, each step's log, JSON and metrics), flattened into
    # $OUT as step_..._file: the device returns at most 8 files, two folders down, so the
    # compilation cache, checkpoints and figures stay on the machine for a later call to fetch.
    n=0
    while IFS= read -r -d '' f; do
        f=${f#./}
        cp "$R/$f" "$OUT/$(echo "$f" | tr / _)"
        n=$((n + 1))
    done < <(cd "$R" && find . \( -path ./jaxcache -o -path ./.seen -o -name checkpoints -o -name tb \) -prune -o \
                 -type f \( -name queue.log -o -name log.txt -o -name '*.json' -o -name metrics.jsonl \) -print0 | sort -z)
    [ "$n" -le 8 ] || echo "[collect] $n result files in \$OUT; the device returns 8 of them: fetch the rest by name"
fi
