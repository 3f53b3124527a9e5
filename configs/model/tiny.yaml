# VeteranAD, tiny: small enough for PPO on two CPU cores (benchmarks/model_latency.py measures it).
# Every knob of rl_veteranad/model/config.py; a key it does not know is refused.
cameras:                      # the rig the model takes (configs/env/cameras/tiny.yaml): 3 x 128x72
  num: 3
  height: 72
  width: 128
encoder:                      # ResNet image encoder
  depth: 18                   # 18 | 34: blocks per stage (2,2,2,2) | (3,4,6,3)
  base_channels: 16           # stage widths 16, 32, 64 (ResNet: 64, 128, 256, 512)
  num_stages: 3               # F_img at stride 8 (9x16 per camera): neck of stages 2 and 3
bev:                          # the env's label grid (configs/env/common.yaml bev) at a coarser model resolution
  x_min: -32.0
  x_max: 96.0
  y_min: -32.0
  y_max: 32.0
  resolution: 2.0             # [m] F_BEV 64 x 32 cells
  label_resolution: 1.0       # [m] bev_logits 128 x 64, as bev_semantics
  label_upsampling: bilinear  # bilinear: one prediction per F_BEV cell, upsampled | subcells: one per label cell
  classes: 4                  # background, drivable, lane marking, vehicle
lss:                          # lift-splat image-to-BEV
  depth_min: 2.0              # [m] depth bin centres, along the optical axis
  depth_max: 92.0
  depth_bins: 48
  depth_spacing: log          # linear | log: 8.5 % apart, as fine in AbsRel near as far
  z_min: -1.0                 # [m] frustum points splatted only between these heights (pooling: splat)
  z_max: 3.0
  context_channels: 32
  blocks: 0                   # residual blocks on F_BEV after the pooling
  pooling: sample             # splat (LSS) | sample: every BEV cell reads the cameras at its column's points,
  sample_heights: [0.0, 0.5, 1.0, 1.5]  # [m]  weighted by the depth probability there (docs/design_choices.md)
agents:
  queries: 16                 # as many as the env's agents_max rows
  blocks: 1                   # Transformer blocks over the BEV tokens
  query_init: heatmap_peaks   # learned (DETR) | heatmap_peaks: the queries start at the peaks of an agent-centre heatmap
planning:
  modes: 20                   # M anchored trajectories
  steps: 8                    # T poses at 0.5 s
  decoding: ar                # ar | nar (paper ablation)
  position_guided_perception: true
  position_guided_planning: true
  image_attention: true
  bev_attention: true
  agent_attention: true
  sampling_points: 4          # deformable samples per guiding point
  reference_height: 0.75      # [m] guiding points are looked at half a vehicle above the ground
loss:                         # paper lambda_1..4: 10 on NAVSIM, 1 on Bench2Drive
  lambda_bev: 1.0
  lambda_agent: 1.0
  lambda_reg: 1.0
  lambda_cls: 1.0
  focal_alpha: 0.25
  focal_gamma: 2.0
  lambda_depth: 1.0           # LSS depth distribution vs the rendered depth (BEVDepth); 0: off (ablation)
  classification: cross_entropy  # L_cls on S_f: cross_entropy (softmax over the M modes) | focal (sigmoid, the paper)
  lambda_heatmap: 1.0         # the agent-centre heatmap (CenterNet focal loss) of query_init heatmap_peaks
  bev_class_weights: [1.0, 1.0, 1.0, 3.0]  # L_BEV per class: background, drivable, marking, vehicle (<1 % of cells)
channels: 64                  # C
heads: 4
ffn_channels: 128
position_scale: 32.0          # [m] positions enter / leave MLPs divided by this
speed_scale: 10.0             # [m/s] likewise speeds
