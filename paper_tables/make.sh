#!/usr/bin/env bash
# Regenerate every file in paper_tables/ from the run directories in results/.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m ablate table results -o paper_tables/table1_longest6.tex
python -m ablate table results --format markdown -o paper_tables/table1_longest6.md
python -m ablate table results --suite town05long -o paper_tables/table2_town05long.tex
# plots go next to the results they read unless told otherwise: the paper's copies are asked for here
python -m ablate plot results --out-dir paper_tables
python -m ablate plot results --suite town05long --kind scores --out-dir paper_tables
