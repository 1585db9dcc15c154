#!/usr/bin/env bash
# Regenerate every file in paper_tables/ from the reference study in results/: its run
# directories and the expert's reference rows (results/expert-quick and its blinded evaluations).
set -euo pipefail
cd "$(dirname "$0")/.."
SOURCES=(results results/expert-quick/eval)
python -m ablate table "${SOURCES[@]}" -o paper_tables/table1_longest6.tex
python -m ablate table "${SOURCES[@]}" --format markdown -o paper_tables/table1_longest6.md
python -m ablate table "${SOURCES[@]}" --suite town05long -o paper_tables/table2_town05long.tex
python -m ablate table "${SOURCES[@]}" --suite town05long --format markdown -o paper_tables/table2_town05long.md
python -m ablate table "${SOURCES[@]}" --abilities --format markdown -o paper_tables/abilities_longest6.md
python -m ablate table "${SOURCES[@]}" --endings --format markdown -o paper_tables/endings_longest6.md
python -m ablate table "${SOURCES[@]}" --ds-loss --format markdown -o paper_tables/ds_loss_longest6.md
# the seed-aware paired tests against Ours the README's claims quote
python -m ablate table "${SOURCES[@]}" --compare spatial --compare-output paper_tables/compare_longest6.txt -o /dev/null
python -m ablate table "${SOURCES[@]}" --suite town05long --compare spatial \
    --compare-output paper_tables/compare_town05long.txt -o /dev/null
# plots go next to the results they read unless told otherwise: the paper's copies are asked for here
python -m ablate plot "${SOURCES[@]}" --out-dir paper_tables
python -m ablate plot "${SOURCES[@]}" --suite town05long --kind scores --out-dir paper_tables
