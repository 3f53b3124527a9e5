# VeteranAD as in the paper (Implementation details): ResNet-34, three 768x432 images, M = 20 modes, C = 256.
# A GPU config.  The paper trains it with AdamW, lr 2e-4, weight decay 1e-4, batch 32, 16 epochs: those
# knobs belong to the training config (configs/pretrain.yaml), not here.
# Every knob of rl_veteranad/model/config.py; a key it does not know is refused.
cameras:                      # configs/env/cameras/paper.yaml: front-left, front, front-right at 768x432
  num: 3
  height: 432
  width: 768
encoder:
  depth: 34                   # ResNet-34, blocks per stage (3, 4, 6, 3)
  base_channels: 64           # the original widths 64, 128, 256, 512
  num_stages: 4               # F_img at stride 16 (27x48 per camera): neck of stages 3 and 4, as LSS
bev:                          # the env's label grid (configs/env/common.yaml bev)
  x_min: -32.0
  x_max: 96.0
  y_min: -32.0
  y_max: 32.0
  resolution: 1.0             # [m] F_BEV 128 x 64 cells, the label's own resolution
  label_resolution: 1.0
  label_upsampling: bilinear  # F_BEV is on the label grid already (bilinear | subcells)
  classes: 4                  # background, drivable, lane marking, vehicle
lss:
  depth_min: 2.0              # [m] depth bin centres up to the BEV's far edge
  depth_max: 96.0
  depth_bins: 64
  depth_spacing: log          # 6 % apart (tiny: 48 bins, 8.5 %)
  z_min: -1.0
  z_max: 3.0
  context_channels: 64        # as LSS
  blocks: 2
  pooling: sample             # as tiny: every BEV cell a camera sees gets features (docs/design_choices.md)
  sample_heights: [0.0, 0.5, 1.0, 1.5]
agents:
  queries: 16                 # the env's agents_max rows
  blocks: 3
  query_init: heatmap_peaks   # as tiny: the queries start at the peaks of an agent-centre heatmap
planning:
  modes: 20                   # M = 20 as in the paper
  steps: 8                    # T: 4 s at 0.5 s (NAVSIM)
  decoding: ar
  position_guided_perception: true
  position_guided_planning: true
  image_attention: true
  bev_attention: true
  agent_attention: true
  sampling_points: 8
  reference_height: 0.75
loss:                         # paper: lambda_1..4 = 10 on NAVSIM, 1 on Bench2Drive (a closed-loop simulator, like ours)
  lambda_bev: 1.0
  lambda_agent: 1.0
  lambda_reg: 1.0
  lambda_cls: 1.0
  focal_alpha: 0.25
  focal_gamma: 2.0
  lambda_depth: 1.0           # LSS depth distribution vs the rendered depth (BEVDepth); 0: off (ablation)
  classification: cross_entropy  # L_cls on S_f: cross_entropy (softmax over the M modes) | focal (sigmoid, the paper)
  lambda_heatmap: 1.0         # the agent-centre heatmap (CenterNet focal loss)
  bev_class_weights: [1.0, 1.0, 1.0, 3.0]  # background, drivable, marking, vehicle
channels: 256                 # C
heads: 8
ffn_channels: 1024
position_scale: 32.0
speed_scale: 10.0
