$schema: "https://json-schema.org/draft/2020-12/schema"
description: one row of the studio corpus sheet (config/studio.tsv)
type: object
additionalProperties: false
required: [subject_id, source, split]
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
    description: "'synthetic' generates a studio capture of the synthetic world; 'goliath_studio' imports a Goliath relightable head capture (path: its m--…--Head folder)"
    type: string
    enum: [synthetic, goliath_studio]
  path:
    description: capture folder (the Goliath head folder; unused for synthetic subjects)
    type: string
    default: ""
  seed:
    description: seed of a synthetic subject
    type: string
    pattern: "^[0-9]+$"
    default: "0"
  split:
    description: "train subjects build the prior; heldout subjects evaluate it"
    type: string
    enum: [train, heldout]
