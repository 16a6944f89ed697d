$schema: "https://json-schema.org/draft/2020-12/schema"
description: uravatar workflow configuration (config/config.yaml)
type: object
additionalProperties: false
properties:
  scale:
    description: the scale preset every size derives from
    type: string
    enum: [tiny, small, paper]
    default: tiny
  subjects:
    description: path of the phone-scan subject sheet (TSV)
    type: string
    default: config/subjects.tsv
  studio:
    description: path of the studio corpus sheet (TSV)
    type: string
    default: config/studio.tsv
  threads:
    description: CPU threads per job
    type: integer
    minimum: 1
    default: 1
  synthetic:
    description: how the synthetic world renders its captures
    type: object
    additionalProperties: false
    default: {}
    properties:
      light_transport:
        description: "rasterized (Lambert + GGX + shadow maps, fast) or path_traced (Mitsuba 3: subsurface scattering, interreflection, occlusion; seconds per image)"
        type: string
        enum: [rasterized, path_traced]
        default: rasterized
      path_traced_spp:
        description: "samples per pixel of the path-traced ground truth"
        type: integer
        minimum: 1
        default: 64
  ingest:
    description: frame selection of phone scans
    type: object
    additionalProperties: false
    default: {}
    properties:
      min_frames:
        description: "fewest usable frames a scan may have (fewer stops the run with an error)"
        type: integer
        minimum: 2
        default: 8
  colmap:
    description: structure from motion
    type: object
    additionalProperties: false
    default: {}
    properties:
      mask_mode:
        description: "where SIFT features may lie"
        type: string
        enum: [static, head, none]
        default: static
  mesh_track:
    description: PiCA-style mesh tracking
    type: object
    additionalProperties: false
    default: {}
    properties:
      iterations_scale:
        description: "multiplies the step count of every tracking stage (rigid, identity, expression)"
        type: number
        exclusiveMinimum: 0
        default: 1.0
  light_init:
    description: initial environment lights of the light fit
    type: object
    additionalProperties: false
    default: {}
    properties:
      count:
        description: "number of distant lights on the sphere (the paper's N = 512)"
        type: integer
        minimum: 1
        default: 512
  studio_track:
    description: mesh tracking of studio subjects (every calibrated camera)
    type: object
    additionalProperties: false
    default: {}
    properties:
      iterations_scale:
        description: "multiplies the step count of the identity and expression stages"
        type: number
        exclusiveMinimum: 0
        default: 1.0
  prior_train:
    description: training of the universal prior on the studio corpus
    type: object
    additionalProperties: false
    default: {}
    properties:
      steps:
        description: "Adam steps in all (a rerun with more steps continues the checkpoint)"
        type: integer
        minimum: 1
        default: 1000
      batch_size:
        description: "global batch (samples per step over all processes)"
        type: integer
        minimum: 1
        default: 4
      lr:
        description: "Adam learning rate (the paper's 5e-4)"
        type: number
        exclusiveMinimum: 0
        default: 5.0e-4
      checkpoint_every:
        description: "steps between checkpoints (a kill loses at most this many)"
        type: integer
        minimum: 1
        default: 50
      lr_final_fraction:
        description: "the lr decays by a cosine to this fraction of itself over the steps (1: constant)"
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.05
      ssim_weight:
        description: "weight of 1 - SSIM in the reconstruction loss (RGCA's 0.2)"
        type: number
        minimum: 0
        default: 2.0
      gaussian_map_size:
        description: "side of the face Gaussian maps instead of the scale preset's (null); studio_uv and uv_unwrap make the prior's maps at least this size"
        type: [integer, "null"]
        enum: [null, 16, 32, 64, 128, 256, 512, 1024, 2048]
        default: 128
      processes:
        description: "data-parallel worker processes (torchrun; must divide batch_size)"
        type: integer
        minimum: 1
        default: 2
      gpus:
        description: "GPUs the rule asks for (the 'gpu' resource; 0 trains on CPU)"
        type: integer
        minimum: 0
        default: 0
  light_fit:
    description: fitting the scan's lights through the frozen prior
    type: object
    additionalProperties: false
    default: {}
    properties:
      iterations:
        description: "Adam steps on the light intensities (the paper's 3k)"
        type: integer
        minimum: 1
        default: 200
      frames:
        description: "neutral-orbit frames the lights are fitted on"
        type: integer
        minimum: 1
        default: 12
      smoothness:
        description: "weight of the tie between each light and its nearest neighbours, relative to the mean initial intensity (0: the paper's plain L1)"
        type: number
        minimum: 0
        default: 0.02
  finetune:
    description: finetuning the prior on the scan under the fitted lights
    type: object
    additionalProperties: false
    default: {}
    properties:
      steps:
        description: "training steps (the paper's 10k)"
        type: integer
        minimum: 1
        default: 300
      batch_size:
        description: "frames per step"
        type: integer
        minimum: 1
        default: 2
      lr:
        description: "Adam learning rate (the paper's 1e-4)"
        type: number
        exclusiveMinimum: 0
        default: 1.0e-4
      checkpoint_every:
        description: "steps between checkpoints (results/cache/finetune/{subject})"
        type: integer
        minimum: 1
        default: 20
      frames:
        description: "frames trained on, spread over the whole scan"
        type: integer
        minimum: 1
        default: 24
      image_scale:
        description: "frames are resampled by this factor for training"
        type: number
        exclusiveMinimum: 0
        maximum: 1
        default: 0.5
      ssim_weight:
        description: "weight of 1 - SSIM in L_rec (RGCA's 0.2)"
        type: number
        minimum: 0
        default: 0.2
      freeze:
        description: "parts of the prior kept frozen while finetuning"
        type: array
        items: {type: string, enum: [identity_encoder, expression_encoder, geometry_decoder, view_independent_decoder, view_dependent_decoder, eye_model]}
        default: []
      vgg_weights:
        description: "local VGG-16 state dict for the perceptual loss; empty: the documented substitute"
        type: string
        default: ""
      texture_lr_scale:
        description: "the subject's T_mean is trained at this multiple of lr (0: kept fixed, as the paper)"
        type: number
        minimum: 0
        default: 20
      part_lr_scales:
        description: "parts of the prior trained at a multiple of lr"
        type: object
        additionalProperties: false
        default: {}
        properties:
          identity_encoder: {type: number, exclusiveMinimum: 0, default: 1}
          expression_encoder: {type: number, exclusiveMinimum: 0, default: 1}
          geometry_decoder: {type: number, exclusiveMinimum: 0, default: 30}
          view_independent_decoder: {type: number, exclusiveMinimum: 0, default: 1}
          view_dependent_decoder: {type: number, exclusiveMinimum: 0, default: 1}
          eye_model: {type: number, exclusiveMinimum: 0, default: 1}
      geometry_weight:
        description: "weight of L_geo, the guide mesh against the tracked meshes (the prior's is 0.1)"
        type: number
        minimum: 0
        default: 1.0
      face_weight:
        description: "weight of an L1 over the face region (the tracked mesh's face inside the matte) beside L_rec's over the whole matte"
        type: number
        minimum: 0
        default: 10.0
      texture_smoothness:
        description: "weight of the total variation of the finetune's change to the subject's T_mean"
        type: number
        minimum: 0
        default: 1.0
      light_response_tie:
        description: "weight of the tie of the finetuned decoders' light response (transfer, roughness, visibility, normal offsets) to the prior's"
        type: number
        minimum: 0
        default: 300.0
      processes:
        description: "data-parallel worker processes (torchrun; must divide batch_size; 1 on a GPU machine)"
        type: integer
        minimum: 1
        default: 2
      guide_geometry:
        description: "where the guide mesh's head comes from when the avatar is driven by a tracked mesh: decoded (D_g from the code, the paper) or tracked (the driving ΔG itself)"
        type: string
        enum: [decoded, tracked]
        default: tracked
  baseline_fit:
    description: the FLARE-style baseline the evaluation compares with
    type: object
    additionalProperties: false
    default: {}
    properties:
      iterations:
        description: "Adam steps of the baseline's fit"
        type: integer
        minimum: 1
        default: 600
      frames:
        description: "neutral-orbit frames the baseline is fitted on"
        type: integer
        minimum: 1
        default: 16
  export:
    description: the exported avatar's renders and videos
    type: object
    additionalProperties: false
    default: {}
    properties:
      environments:
        description: "library environments of relit.png (uravatar.render.environments)"
        type: array
        items: {type: string, enum: [sky_sun, indoor_window, studio_colored]}
        minItems: 1
        default: [sky_sun, indoor_window, studio_colored]
      size:
        description: "side of the exported renders and videos (pixels)"
        type: integer
        minimum: 16
        default: 192
      turntable_frames:
        description: "frames of turntable.mp4"
        type: integer
        minimum: 2
        default: 32
      sweep_frames:
        description: "frames per sweep of driving.mp4 (transfer, gaze, neck)"
        type: integer
        minimum: 2
        default: 12
      viewer_frames:
        description: "driving frames of the browser viewer (viewer/), spread over driving.mp4's"
        type: integer
        minimum: 1
        default: 6
  presets:
    description: sizes of each scale preset
    type: object
    additionalProperties: false
    required: [tiny, small, paper]
    properties:
      tiny: {$ref: "#/$defs/preset"}
      small: {$ref: "#/$defs/preset"}
      paper: {$ref: "#/$defs/preset"}
required: [presets]
$defs:
  count: {type: integer, minimum: 1}
  preset:
    type: object
    additionalProperties: false
    required: [ingest_max_frames, phone_width, phone_height, phone_fps, neutral_frames, expression_frames, orbit_yaw_deg,
               studio_subjects, studio_views, studio_frames, studio_width, studio_height, studio_lights,
               heldout_views, heldout_frames, template_columns, template_rows, eye_segments,
               texture_size, eye_texture_size, environment_width, environment_lights,
               shadow_map_size, supersample]
    properties:
      ingest_max_frames: {description: "most frames ingest keeps from a phone scan", type: integer, minimum: 2}
      phone_width: {description: "phone frame width in pixels (even, portrait so < phone_height)", type: integer, minimum: 16, multipleOf: 2}
      phone_height: {description: "phone frame height in pixels (even)", type: integer, minimum: 16, multipleOf: 2}
      phone_fps: {description: "phone video frame rate", type: number, exclusiveMinimum: 0, maximum: 240}
      neutral_frames: {description: "frames of the neutral orbit", type: integer, minimum: 8}
      expression_frames: {description: "frames of the expression segment", type: integer, minimum: 0}
      orbit_yaw_deg: {description: "half-range of the orbit's yaw sweep in degrees (the scan needs at least 60)", type: number, minimum: 60, maximum: 90}
      studio_subjects: {$ref: "#/$defs/count"}
      studio_views: {$ref: "#/$defs/count"}
      studio_frames: {description: "studio frames (every third has all lights on)", type: integer, minimum: 3}
      studio_width: {type: integer, minimum: 16}
      studio_height: {type: integer, minimum: 16}
      studio_lights: {description: "point lights in the rig (at least 5 for the groups of 5)", type: integer, minimum: 5}
      heldout_views: {$ref: "#/$defs/count"}
      heldout_frames: {$ref: "#/$defs/count"}
      template_columns: {type: integer, minimum: 16}
      template_rows: {type: integer, minimum: 16}
      eye_segments: {type: integer, minimum: 8}
      texture_size: {type: integer, minimum: 64}
      eye_texture_size: {type: integer, minimum: 32}
      environment_width: {description: "lat-long width (height is half)", type: integer, minimum: 16, multipleOf: 2}
      environment_lights: {description: "median-cut lights per environment (a power of two)", type: integer, enum: [1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024]}
      shadow_map_size: {type: integer, minimum: 32}
      supersample: {type: integer, minimum: 1, maximum: 4}
