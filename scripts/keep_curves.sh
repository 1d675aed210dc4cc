#!/bin/bash
# Copy the held-out learning curves of every training under PATH into docs/evals/curves/NAME.{md,json}, to commit:
# runs/ does not outlive a checkout here, and item 3 of issue 15 reports these curves. Both are written to temporary
# files (ignored by git) and renamed only when both were made, so a kill or a failure leaves the previous pair whole.
# A PATH with no scored training writes nothing and is not an error (a lane goes on); the message says why.
# Usage: scripts/keep_curves.sh PATH NAME
cd "$(dirname "$0")/.."
src=$1; name=$2; out=docs/evals/curves
[ -n "$name" ] || { echo "usage: $0 PATH NAME"; exit 2; }
mkdir -p $out; err=$(mktemp)
if .venv/bin/cogrobot train curves "$src" > $out/.$name.md.tmp 2> $err \
   && .venv/bin/cogrobot train curves "$src" --json > $out/.$name.json.tmp 2>> $err; then
  mv $out/.$name.md.tmp $out/$name.md && mv $out/.$name.json.tmp $out/$name.json
else
  echo "$0: no curves copied from $src: $(tail -1 $err)"
fi
rm -f $err $out/.$name.md.tmp $out/.$name.json.tmp
