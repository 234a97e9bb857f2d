#!/bin/bash
# session 5 figure: docs/figures/s5_validation_variants.png from the committed episode records (run from the repo root)
S4=docs/data/s4
R=docs/data/s5
.venv/bin/python experiments/plot_variants.py --out docs/figures/s5_validation_variants.png \
 --reference "greedy|$S4/rules_s3models.jsonl|greedy" \
 --variant "paper protocol, gamma 0.99 (s3 models)|$S4/rules_s3models.jsonl|m0,m1,m2,m3,m4" \
 --variant "greedy-evaluation target (speed-feature data)|$R/rules_greedy_eval.jsonl|m0,m1" \
 --variant "one candidate gap per lane (s3 models)|$R/rules_lanes_s3.jsonl|lanes:m0" \
 --variant "gamma 0.98|$R/rules_gamma098.jsonl|m0,m1" \
 --variant "gamma 0.97|$R/rules_gamma097.jsonl|m0,m1" \
 --variant "gamma 0.95|$R/rules_gamma095.jsonl|m0,m1,m2,m3,m4" \
 --variant "gamma 0.95 ensemble: argmax mean q|$R/rules_gamma095.jsonl|mean" \
 --variant "gamma 0.95 + planned-speed gap feature|$R/rules_gamma095_speed.jsonl|m0,m1" \
 --variant "gamma 0.95 ensemble: greedy unless unanimous|$R/rules_gamma095.jsonl|unanimous:0" \
 --variant "gamma 0.9|$R/rules_gamma090.jsonl|m0,m1" \
 --variant "gamma 0.99 models override gamma 0.95 if unanimous|$R/rules_horizon.jsonl|unanimous:0|anchor=gamma095"
