#!/usr/bin/env bash
# Rebuilds the bundled dynamics network from nothing on a 2-core CPU: the fresh-size dataset,
# the second-engine test split, the ablation runs and the final run, then the evaluation.
# Every step resumes where it stopped (datasets by shard, training from runs/*/last.*), so the
# script can be rerun after an interruption. Run from the repository root.
set -euo pipefail

# 1. Data (about 30 min with 2 workers): 24 000 training scenes of 1-6 objects and three
#    consecutive pushes each (72 000 pushes, 6x the thesis's 12 000), sizes drawn continuously
#    over the official ranges; validation, test and 5-push sequences of fresh sizes too.
sqpd data generate data/fresh --sizes fresh --train 24000 --val 1500 --test 1200 \
    --sequences 300 --train-pushes 3 --objects 1,2,3,4,5,6 --seed 1 --workers 2
# The second engine (PyBullet; never trained on), and the thesis-protocol data of the
# thesis-protocol row (models/weights/thesis) and of the 5-6 object split.
sqpd data generate data/bullet --engine pybullet --sizes fresh --train 0 --val 0 --test 1200 \
    --objects 1,2,3,4,5,6 --seed 2 --workers 2
sqpd data generate data/push --train 12000 --val 1200 --test 1200 --sequences 200 \
    --sequence-length 5 --seed 0 --workers 2
sqpd data generate data/many --train 0 --val 0 --test 400 --objects 5,6 --seed 0 --workers 2

# 2. The ablation: one change at a time on the first 24 000 training records, 20 epochs each,
#    two runs at a time on one thread each (runs/ablation/00-thesis-protocol is a copy of
#    models/weights/thesis/dynamics.*, trained by the thesis protocol on data/push).
mkdir -p runs/ablation/00-thesis-protocol
cp models/weights/thesis/dynamics.safetensors runs/ablation/00-thesis-protocol/best.safetensors
cp models/weights/thesis/dynamics.json runs/ablation/00-thesis-protocol/best.json
ablation() {
    sqpd train dynamics --data data/fresh --out "runs/ablation/$1" --max-train 24000 \
        --epochs 20 --threads 1 "${@:2}"
}
ablation 01-fresh-data &
ablation 02-contact --contact-features &
wait
ablation 03-noise --contact-features --input-noise 0.001 &
ablation 04-rollout --contact-features --rollout-weight 1.0 &
wait

# 3. The final runs on every training record (61 611 clean pushes): contact features (input
#    noise made no difference and is left out), 30 epochs, then 8 epochs of fine-tuning with the
#    two-step term, which cut the error after 5 chained pushes by a quarter in the ablation.
sqpd train dynamics --data data/fresh --out runs/dynamics_fresh --epochs 30 --threads 1 \
    --contact-features
sqpd train dynamics --data data/fresh --out runs/dynamics_fresh_rollout \
    --init runs/dynamics_fresh/best --epochs 8 --lr 3e-4 --threads 1 --contact-features \
    --rollout-weight 1.0
mkdir -p runs/ablation/05-full-data runs/ablation/06-rollout-finetune
cp runs/dynamics_fresh/best.* runs/ablation/05-full-data/
cp runs/dynamics_fresh_rollout/best.* runs/ablation/06-rollout-finetune/
sqpd models copy runs/dynamics_fresh_rollout/best models/weights/dynamics

# 4. The evaluation (models/EVALUATION.md).
sqpd eval --sections gt,many,fresh,bullet,ablation,steps --official runs/official/dynamics \
    --threads 2
