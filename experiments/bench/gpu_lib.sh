# Helpers for gpu_foundation.sh's parts (sourced; $OUT must be set). Tested in tests/experiments/test_bench_tools.py.
filter() { grep -v -i -E "warp|ncon|warn|it/s\]|it/s,"; }
# at most 8 files come back from $OUT: a part that writes a tree packs it into one archive
pack() { tar czf "$OUT/$1.tgz" -C "$OUT" "$1" && rm -rf "${OUT:?}/$1"; }
# a part run twice in one call (hopper's pair, then halfcheetah's) finds the first run's archive: it is
# unpacked first, so the second archive and merged table hold both runs (the sixty-seventh session's
# second pref run overwrote the first's pref.tgz, and walker2d's JSON was lost)
unpack() { if [[ -f $OUT/$1.tgz ]]; then tar xzf "$OUT/$1.tgz" -C "$OUT" && rm -f "$OUT/$1.tgz"; fi; }
