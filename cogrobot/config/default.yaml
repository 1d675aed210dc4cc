# The embedded default run (`make demo`, or `cogrobot run` without --config): the whole flow-guided
# video experiment, small enough for a 2-core CPU (14 minutes on a nearly idle 2-core machine, 19 on about
# one loaded core; docs/results.md). Every size is a config value: the paper's
# scale (256x256 frames, CogVideoX-2B, thousands of steps) is another config, not other code.
name: demo
output_dir: runs
seed: 0
simulator: {type: aloha, task: transfer-cube, image_size: 64}   # the handover task, rendered at 64x64
episodes: {source: simulate, count: 12}                       # scripted-expert demonstrations
flow: {type: dis}                                             # OpenCV DIS ground-truth flow
text_encoder: {type: minilm}                                  # offline all-MiniLM-L6-v2 tokens
# latent DiT + causal AE; x0 target; the first frame's pixels beside its latent (docs/models.md)
generator: {type: dit-small, size: small, prediction_type: sample, first_frame_pixels: true}
conditioner: {type: concat}                                   # the paper's flow conditioning; `none` = SFT
data: {size: 64, num_frames: 17, val_fraction: 0.2}          # stride 4, interval 2 unless a preset says otherwise
train:
  steps: 300
  batch_size: 8
  log_every: 10
  checkpoint_every: 100
  per_task: {autoencoder: {steps: 600}}       # format-2 autoencoder: ~0.8x a DiT step here (docs/models.md)
# 16 validation clips; text-to-flow sampled in one step (its x0 prediction: the posterior mean, which
# the flow metrics reward); flow-guided compositing: pixels the predicted flow moves < 1.5 px show the
# observed frame (docs/evaluation.md). Chosen on a seed-0 run, confirmed on seed 1 (docs/results.md).
sampling: {clips: 16, steps: 10, flow_steps: 1, static_px: 1.5, report_samples: 4}
