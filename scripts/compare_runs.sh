#!/usr/bin/env bash
# Compare two runs of the workflow file by file: compare_runs.sh REFERENCE_DIR NEW_DIR
# (each a --directory of a run, e.g. two `spineflow demo-cohort DIR` + snakemake runs of
# different commits). Prints every file under results/ and reports/ that is not byte-identical;
# a difference that disappears once the report's "Generated ..." timestamp, the stages' measured
# "seconds" and the two run folders' paths are masked is counted as path/timestamp-only. Logs are
# not compared.
set -euo pipefail
ref=$(cd "$1" && pwd); new=$(cd "$2" && pwd)
total=0; same=0; masked=0; different=0
mask() { sed -e "s#$2#RUN#g" -e 's/Generated [0-9-]* [0-9:]* UTC/Generated TIME/' \
  -e 's/"seconds": [0-9.e+-]*/"seconds": TIME/' "$1"; }
while IFS= read -r file; do
  case "$file" in *.log|*/.snakemake_timestamp) continue;; esac
  total=$((total + 1))
  if [ ! -e "$new/$file" ]; then echo "missing in new: $file"; different=$((different + 1))
  elif cmp -s "$ref/$file" "$new/$file"; then same=$((same + 1))
  elif cmp -s <(mask "$ref/$file" "$ref") <(mask "$new/$file" "$new"); then masked=$((masked + 1))
  else echo "differs: $file"; different=$((different + 1)); fi
done < <(cd "$ref" && find results reports -type f | sort)
extra=$(comm -13 <(cd "$ref" && find results reports -type f | sort) \
                 <(cd "$new" && find results reports -type f | sort) | grep -v '\.log$' || true)
[ -z "$extra" ] || printf 'only in new:\n%s\n' "$extra"
echo "files: $total  byte-identical: $same  path/timestamp only: $masked  different: $different"
