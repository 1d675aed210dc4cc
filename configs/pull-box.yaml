# Video experiment on 100 Realman dual-arm pull-box demonstrations (the paper's real-robot task, here in
# simulation, issue 18: both arms place a rope behind a box and pull it towards them), 64x64.
# Make the demonstrations first:
#   cogrobot sim demos --sim realman --task pull-box --episodes 100 --geometry --out data/demos/pull-box
name: pull-box
output_dir: runs/results
seed: 0
episodes: {source: folder, path: data/demos/pull-box}
flow: {type: dis}
text_encoder: {type: minilm}
generator: {type: dit-small, size: small, prediction_type: sample, first_frame_pixels: true}
conditioner: {type: concat}
data: {size: 64, num_frames: 17, val_fraction: 0.1}
train:
  steps: 1500
  batch_size: 8
  log_every: 25
  checkpoint_every: 250
  per_task: {autoencoder: {steps: 800}}
sampling: {clips: 16, steps: 10, flow_steps: 1, static_px: 1.5, report_samples: 4}   # session 5's threshold, what the closed-loop rows plan at (docs/results.md)
