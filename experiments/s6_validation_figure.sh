#!/bin/bash
# session 6 figure: docs/figures/s6_validation_variants.png from the committed episode records (run from the repo root)
S4=docs/data/s4
S5=docs/data/s5
R=docs/data/s6
.venv/bin/python experiments/plot_variants.py --out docs/figures/s6_validation_variants.png \
 --reference "greedy|$S4/rules_s3models.jsonl|greedy" \
 --variant "random data, gamma 0.99 (s3 models)|$S4/rules_s3models.jsonl|m0,m1,m2,m3,m4" \
 --variant "branched data, gamma 0.99|$R/rules_branch.jsonl|m0,m1,m2,m3,m4" \
 --variant "branched, gamma 0.99: argmax mean q|$R/rules_branch.jsonl|mean" \
 --variant "branched, gamma 0.99: greedy unless unanimous|$R/rules_branch.jsonl|unanimous:0" \
 --variant "random data, gamma 0.97 (s5 models)|$S5/rules_gamma097.jsonl|m0,m1" \
 --variant "branched data, gamma 0.97|$R/rules_branch_g097.jsonl|m0,m1" \
 --variant "random data, gamma 0.95 (s5 models)|$S5/rules_gamma095.jsonl|m0,m1,m2,m3,m4" \
 --variant "branched data, gamma 0.95|$R/rules_branch_g095.jsonl|m0,m1,m2,m3,m4" \
 --variant "branched, gamma 0.95: argmax mean q|$R/rules_branch_g095.jsonl|mean" \
 --variant "branched, gamma 0.95: greedy unless unanimous|$R/rules_branch_g095.jsonl|unanimous:0" \
 --variant "branched: 0.95 ensemble unless all 0.99 models agree|$R/rules_branch_anchor.jsonl|unanimous:0|anchor=branch_g095"
