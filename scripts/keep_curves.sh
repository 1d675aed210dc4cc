#!/bin/bash
# Copy the held-out learning curves of every training under PATH into docs/evals/curves/NAME.{md,json}, to commit:
# runs/ does not outlive a checkout here, and item 3 of issue 15 reports these curves. Written to a temporary file
# and renamed, so a kill leaves the previous copy whole. A PATH with no scored training writes nothing (and is not
# an error: a lane goes on).
# Usage: scripts/keep_curves.sh PATH NAME
cd "$(dirname "$0")/.."
src=$1; name=$2; out=docs/evals/curves
[ -n "$name" ] || { echo "usage: $0 PATH NAME"; exit 2; }
mkdir -p $out; err=$(mktemp)
for fmt in md json; do
  flag=(); [ $fmt = json ] && flag=(--json)
  if .venv/bin/cogrobot train curves "$src" "${flag[@]}" > $out/.$name.$fmt.tmp 2> $err; then
    mv $out/.$name.$fmt.tmp $out/$name.$fmt
  else
    echo "$0: no curves under $src ($(tail -1 $err))"; rm -f $out/.$name.$fmt.tmp; break
  fi
done
rm -f $err
