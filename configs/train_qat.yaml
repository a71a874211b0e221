# Quantization-aware fine-tuning (training/qat.py) of a trained keypoint model, so that its INT8
# export passes the zoo's accuracy gate: `make qat CLASS=chair` after `make train CLASS=chair`.
# The values below change configs/train.yaml; the rest (data, crops, augmentation) is the float
# run's. model.* must match the float run's, input size included (--set as for that run).
base: train.yaml
name: "{cls}_qat"
model:
  init_from: cache/runs/{cls}_small/best.pt   # the float model to fine-tune
optim:
  lr: 2.0e-4
schedule:
  steps: 2400
  warmup_steps: 50
qat:
  enabled: true
  freeze_observers_step: 1600     # activation ranges stop moving after this step (0: never)
eval:
  every_epochs: 1000              # validate at the end only
