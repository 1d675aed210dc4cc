# The embedded default run (`make demo`, or `cogrobot run` without --config): the whole flow-guided
# video experiment, small enough for a 2-core CPU (15 minutes on an idle 2-core AMD EPYC without bf16;
# docs/results.md, session 9). Every size is a config value: the paper's
# scale (256x256 frames, CogVideoX-2B, thousands of steps) is another config, not other code.
name: demo
output_dir: runs
seed: 0
simulator: {type: aloha, task: transfer-cube, image_size: 64}   # the handover task, rendered at 64x64
episodes: {source: simulate, count: 12}                       # scripted-expert demonstrations
flow: {type: dis}                                             # OpenCV DIS ground-truth flow
text_encoder: {type: minilm}                                  # offline all-MiniLM-L6-v2 tokens
# latent DiT + causal AE; x0 target; the first frame's pixels beside its latent (docs/models.md). The
# autoencoder is the shipped one, frozen (trained once on 48 other transfer-cube demos, seeds 1000-1047;
# its provenance.json), as the paper freezes a pretrained video VAE: the demo trains no autoencoder.
generator: {type: dit-small, size: small, prediction_type: sample, first_frame_pixels: true,
            autoencoder_path: "builtin:dit-small-ae-aloha-64"}
conditioner: {type: concat}                                   # the paper's flow conditioning; `none` = SFT
data: {size: 64, num_frames: 17, val_fraction: 0.2}          # stride 4, interval 2 unless a preset says otherwise
train:
  steps: 600                                  # text-to-flow and flow-to-video each
  batch_size: 8
  log_every: 10
  checkpoint_every: 100
  per_task: {autoencoder: {steps: 600}}       # only when autoencoder_path is null: the format-2 autoencoder
# every validation clip (the 2 held-out demos give 35; at most 48 are scored); text-to-flow sampled in
# one step (its x0 prediction: the posterior mean, which the flow metrics reward); flow-guided
# compositing: pixels the predicted flow moves < 0.5 px show the observed frame (docs/evaluation.md),
# the best of 0.25-1.5 px on 32 clips of the train split (docs/results.md, session 20; 1.5 px before).
sampling: {clips: 48, steps: 10, flow_steps: 1, static_px: 0.5, report_samples: 4}
