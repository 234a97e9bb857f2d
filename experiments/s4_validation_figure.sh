#!/bin/bash
# session 4 figure: docs/figures/s4_validation_variants.png from the committed episode records (run from the repo root)
R=docs/data/s4
.venv/bin/python experiments/plot_variants.py --out docs/figures/s4_validation_variants.png \
 --reference "greedy|$R/rules_s3models.jsonl|greedy" \
 --variant "paper protocol (s3 models, 145K random)|$R/rules_s3models.jsonl|m0,m1,m2,m3,m4" \
 --variant "same models, target networks|$R/rules_s3models.jsonl|m0@target,m1@target,m2@target,m3@target,m4@target" \
 --variant "ensemble: argmax mean q|$R/rules_s3models.jsonl|mean" \
 --variant "ensemble: greedy unless confident (c=1)|$R/rules_s3models.jsonl|anchor:1" \
 --variant "ensemble: greedy unless unanimous|$R/rules_s3models.jsonl|unanimous:0" \
 --variant "planned-speed gap feature (145K)|$R/rules_ext_huber.jsonl|m0,m1,m2,m3,m4" \
 --variant "mixed greedy/random data (145K)|$R/rules_mix50.jsonl|m0,m1,m2" \
 --variant "random + mixed data (290K)|$R/rules_rand_mix50.jsonl|m0,m1,m2" \
 --variant "change penalty -0.1|$R/rules_pen.jsonl|m0,m1" \
 --variant "change penalty -0.3|$R/rules_pen0.3.jsonl|m0,m1" \
 --variant "dueling head|$R/rules_duel.jsonl|m0,m1"
