# uravatar workflow configuration. Validated against workflow/schemas/config.schema.yaml;
# see config/README.md for every key.

# Scale preset: tiny (2 CPU cores, minutes), small, paper (published sizes, GPUs).
scale: tiny

# Subject sheets (paths relative to the working directory).
subjects: config/subjects.tsv
studio: config/studio.tsv

# CPU threads per job. Outputs are reproducible for a fixed thread count. One: at tiny a job on
# two threads is no faster than on one (benchmarks/RESULTS.md), so Snakemake runs two jobs side
# by side on a 2-core machine instead.
threads: 1

# The synthetic world's renderer: rasterized (Lambert + GGX + shadow maps + irradiance
# diffusion: fast, and nearly the FLARE-style baseline's own model) or path_traced (Mitsuba 3:
# subsurface scattering, interreflection and occlusion under the whole environment map, which
# a BRDF on a mesh cannot represent; seconds per image, too slow for the demo's budget:
# benchmarks/RESULTS.md, "Path-traced ground truth").
synthetic:
  light_transport: rasterized
  path_traced_spp: 64

# Frame selection of phone scans (the cap on selected frames is the preset's ingest_max_frames).
ingest:
  min_frames: 8

# Structure from motion: feature masks. static = ignore the person in the expression segment
# (only the room is static there), head = keep only the person in the neutral orbit, none.
colmap:
  mask_mode: static

# Mesh tracking: scale the step count of every stage (more steps, tighter fit, longer run).
mesh_track:
  iterations_scale: 1.0

# Light initialisation: distant lights "uniformly distributed on the sphere" that the light fit
# starts from (URAvatar Sec. 3.3.1; the paper's N = 512).
light_init:
  count: 512

# Studio corpus tracking (the phone tracker over every calibrated camera).
studio_track:
  iterations_scale: 1.0

# Universal prior training (URAvatar Sec. 3.2.7; the paper's lr is 5e-4). batch_size is the
# global batch; the lr decays by a cosine to lr_final_fraction of itself over the steps;
# ssim_weight weighs 1 - SSIM in L_rec (RGCA's is 0.2; 2.0 measured better on the held-out
# studio subjects of prior_evaluate, benchmarks/RESULTS.md); gaussian_map_size: side of the face
# Gaussian maps instead of the preset's (null: tiny's 64). 128 was first picked on the demo's
# Table 1 (the test split); re-measured on the validation subject val_a with 1000-step priors
# on the plain grid UV layout (before the face-weighted one, docs/model.md),
# 128 leads 64 on every metric for ours (MAE 0.0824 / 0.0891, SSIM 0.7992 / 0.7502), though the
# FLARE-style baseline leads both (MAE 0.0502; benchmarks/RESULTS.md); processes > 1 trains data-parallel under torchrun: one
# worker per GPU (set it to the GPU count), or one thread each on CPU (2 on a 2-core machine:
# 1.53x faster per step at 128², benchmarks/RESULTS.md; the rule takes that many cores); gpus is
# the rule's resource (1: the job takes one free GPU of the machine, so set processes to 1).
prior_train:
  steps: 1000
  batch_size: 4
  lr: 5.0e-4
  checkpoint_every: 50
  lr_final_fraction: 0.05
  ssim_weight: 2.0
  gaussian_map_size: 128
  processes: 2
  gpus: 0

# Light fit (URAvatar Sec. 3.3.1; the paper runs 3k iterations): Adam steps and neutral-orbit
# frames the lights are fitted on.
light_fit:
  iterations: 200
  frames: 12
  # Without a tie the 512 lights fitted to one scan are a patchwork of saturated colours. 0.02 gives
  # a plausible map at the same figures on validation: glasses_talking self-reenactment 24.97 dB
  # (0: 24.99), val_a held-out relighting MAE / MSE / SSIM 0.0841 / 0.0134 / 0.7731 (0: 0.0837 /
  # 0.0145 / 0.7694) (validation only; docs/personalize.md).
  smoothness: 0.02

# Finetuning (URAvatar Sec. 3.3.2; the paper: lr 1e-4, 10k iterations): the prior's encoders and
# decoders on the scan's frames under the frozen fitted lights. frames are spread over the whole
# scan (orbit and expressions), resampled by image_scale, and splatted with the low-pass dilation
# scaled by image_scale^2, so a training render is the full-resolution avatar area-averaged
# (validation: lp_s32 29.39 -> 30.37 dB, lp_s29 28.27 -> 28.51, glasses_talking 25.32 -> 25.27,
# val_a MAE 0.0820 -> 0.0851; docs/personalize.md); freeze keeps parts of the prior frozen
# (none, as the paper); vgg_weights: a local VGG-16 state dict (torchvision names) for L_perc,
# empty for the documented substitute. texture_lr_scale trains the subject's T_mean at that
# multiple of lr (0: fixed, as the paper); 50 (at 150 steps) was chosen on the validation clip
# glasses_talking (self-reenactment 20.92 -> 23.06 dB) and the validation subject val_a (held-out
# relighting SSIM 0.768 -> 0.799); with the face-weighted UV layout (2.5x the face texels), 20:
# glasses_talking 25.16 -> 25.27 dB, val_a MAE / SSIM 0.0938 / 0.7679 -> 0.0921 / 0.7721. part_lr_scales trains named parts of the prior at a multiple
# of lr and geometry_weight weighs L_geo (the guide mesh against the tracked meshes): with the
# guide-mesh decoder at 30x, L_geo at 1.0 and 300 steps, glasses_talking went from 23.06 to
# 23.68 dB with val_a's relighting MAE unchanged (0.0824 -> 0.0821); the expression encoder at
# 30x too reached 24.61 dB but relit val_a worse (MAE 0.0972) (validation only; docs/personalize.md).
# guide_geometry: tracked places the guide mesh's head by the driving ΔG when the avatar is driven
# by a tracked mesh (decoded: D_g's, the paper); glasses_talking 23.68 -> 24.99 dB, val_a MAE
# 0.0880 -> 0.0844 (validation only; docs/personalize.md). processes > 1 trains data-parallel under
# torchrun, one thread each: the same global batch and noise, so the same losses to float precision;
# its training loop 1.58x faster on 2 cores (benchmarks/RESULTS.md; set 1 on a GPU machine).
# face_weight weighs an L1 over the face region beside L_rec's over the whole matte: 10 against 0
# on the validation clip glasses_talking 25.27 -> 25.34 dB (SSIM 0.7814 -> 0.7863), val_a's held-out
# relighting MAE / SSIM 0.0921 / 0.7721 -> 0.0819 / 0.7982 (validation only; docs/personalize.md).
# texture_smoothness weighs the total variation of the finetune's change to T_mean: without it the
# finetuned map is a coloured checkerboard; 1.0 against 0 on glasses_talking 25.34 / 0.7863 ->
# 25.32 / 0.7885, val_a 0.0819 / 0.7982 -> 0.0820 / 0.7983, a clean map (validation only;
# docs/personalize.md).
# light_response_tie ties the finetuned decoders' light response (D_fi's transfer residuals and
# roughness, D_fv's visibility and normal offsets) to the frozen prior's: trained freely they bake
# the scan's light in, and the avatar relit val_a's held-out environments worse than the zero-shot
# prior (MAE / MSE / SSIM 0.0851 / 0.0135 / 0.7847 against 0.0786 / 0.0118 / 0.7818). 300 is the
# smallest weight tried that relights better than the prior on all three (0.0774 / 0.0113 / 0.8009;
# 100: MAE 0.0794); glasses_talking's self-reenactment 25.27 -> 24.89 dB (validation only;
# docs/personalize.md).
finetune:
  steps: 300
  batch_size: 2
  lr: 1.0e-4
  checkpoint_every: 20
  frames: 24
  image_scale: 0.5
  ssim_weight: 0.2
  freeze: []
  vgg_weights: ""
  texture_lr_scale: 20
  part_lr_scales: {geometry_decoder: 30}
  geometry_weight: 1.0
  guide_geometry: tracked
  face_weight: 10.0
  texture_smoothness: 1.0
  light_response_tie: 300.0
  processes: 2

# The FLARE-style baseline of the evaluation (a mesh with a fitted albedo texture, Lambertian +
# Cook-Torrance under 512 distant lights, no learned transfer): Adam steps, neutral-orbit frames.
baseline_fit:
  iterations: 600
  frames: 16

# Export (10_export): library environments the avatar is relit under in relit.png, the side of
# the exported renders and videos, turntable frames, frames per driving sweep, and the driving
# frames the browser viewer (viewer/, `uravatar view SUBJECT`) can show, about 6.4 MB each.
export:
  environments: [sky_sun, indoor_window, studio_colored]
  size: 192
  turntable_frames: 32
  sweep_frames: 12
  viewer_frames: 6

# Every size in the pipeline derives from the chosen preset.
presets:
  tiny:
    ingest_max_frames: 60
    phone_width: 180
    phone_height: 320
    phone_fps: 30
    neutral_frames: 60
    expression_frames: 30
    orbit_yaw_deg: 65
    studio_subjects: 10
    studio_views: 6
    studio_frames: 9
    studio_width: 128
    studio_height: 128
    studio_lights: 32
    heldout_views: 3
    heldout_frames: 5
    template_columns: 96
    template_rows: 72
    eye_segments: 16
    texture_size: 512
    eye_texture_size: 128
    environment_width: 128
    environment_lights: 16
    shadow_map_size: 256
    supersample: 2
  small:
    ingest_max_frames: 150
    phone_width: 360
    phone_height: 640
    phone_fps: 30
    neutral_frames: 150
    expression_frames: 90
    orbit_yaw_deg: 65
    studio_subjects: 32
    studio_views: 16
    studio_frames: 30
    studio_width: 256
    studio_height: 256
    studio_lights: 128
    heldout_views: 5
    heldout_frames: 4
    template_columns: 192
    template_rows: 144
    eye_segments: 24
    texture_size: 1024
    eye_texture_size: 256
    environment_width: 256
    environment_lights: 64
    shadow_map_size: 512
    supersample: 2
  paper:
    ingest_max_frames: 300
    phone_width: 1080
    phone_height: 1920
    phone_fps: 30
    neutral_frames: 600
    expression_frames: 600
    orbit_yaw_deg: 65
    studio_subjects: 342
    studio_views: 110
    studio_frames: 300
    studio_width: 1024
    studio_height: 1024
    studio_lights: 460
    heldout_views: 8
    heldout_frames: 16
    template_columns: 512
    template_rows: 384
    eye_segments: 48
    texture_size: 2048
    eye_texture_size: 512
    environment_width: 1024
    environment_lights: 256
    shadow_map_size: 1024
    supersample: 2
