#!/usr/bin/env bash
# The Markdown table of a criterion run's output (what `scripts/device.sh
# criterion` saves as criterion.txt): one row a bench, criterion's lower
# bound, estimate and upper bound of the time per iteration.
#   scripts/criterion-table.sh docs/runs/...-criterion.txt
set -euo pipefail
echo "| group | bench | low | estimate | high |"
echo "|---|---|---|---|---|"
grep -B1 -E "^ +time: +\[" "$1" | grep -v '^--' | paste - - \
  | sed -E 's/^([^/]*)\/([^\t]*)\t +time: +\[([^ ]+ [^ ]+) ([^ ]+ [^ ]+) ([^ ]+ [^ ]+)\]/| \1 | \2 | \3 | \4 | \5 |/'
