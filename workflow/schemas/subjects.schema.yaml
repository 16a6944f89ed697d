$schema: "https://json-schema.org/draft/2020-12/schema"
description: one row of the phone-scan subject sheet (config/subjects.tsv)
type: object
additionalProperties: false
required: [subject_id, source]
if:
  properties: {source: {not: {const: synthetic}}}
then:
  required: [path]
properties:
  subject_id:
    description: "a subject id may use only letters, digits, '_' and '-' (it becomes a folder name)"
    type: string
    pattern: "^[A-Za-z0-9_-]+$"
  source:
    description: "where the scan comes from: 'synthetic' generates a subject of the synthetic world; video (a video file), frames (a folder of PNG/JPEG), dng (a folder of DNG raw stills), exr (a folder of EXR/HDR frames), goliath_phone (a Goliath iPhone Heads/ folder) read the sheet's path"
    type: string
    enum: [synthetic, video, frames, dng, exr, goliath_phone]
  path:
    description: "input path: required unless source is synthetic"
    type: string
    default: ""
  seed:
    description: seed of a synthetic subject
    type: string
    pattern: "^[0-9]+$"
    default: "0"
  environment:
    description: "lighting of the scan: a procedural environment (sky_sun, indoor_window, studio_colored) or a path to a lat-long .exr/.hdr"
    type: string
    pattern: "^(sky_sun|indoor_window|studio_colored|.+\\.(exr|hdr|EXR|HDR))$"
    default: sky_sun
  heldout_environments:
    description: "comma-separated environments (names or .exr/.hdr paths) for held-out relighting captures"
    type: string
    pattern: "^((sky_sun|indoor_window|studio_colored|[^,]+\\.(exr|hdr|EXR|HDR))(,(sky_sun|indoor_window|studio_colored|[^,]+\\.(exr|hdr|EXR|HDR)))*)?$"
    default: ""
  capture:
    description: "how a synthetic subject is scanned: orbit (the phone orbits the still head, then an expression segment; the paper's protocol) or still_camera (a still phone, the head turns, talks and looks around, no segment labels, as a selfie video)"
    type: string
    enum: [orbit, still_camera]
    default: orbit
  split:
    description: "the evaluation split of a synthetic subject: validation (settings are chosen on it) or test (nothing is chosen on it); eval_pooled pools each split's evaluations"
    type: string
    enum: [validation, test]
    default: test
