# The evaluation config (docs/evaluate.md, "Validation and test"): run with
#   ./bin/run-workflow --configfile config/evaluation.yaml
# on top of config/config.yaml. It replaces the subject sheet with evaluation_subjects.tsv:
# one validation subject, on which settings are chosen, and three test subjects of different
# identities and skin tones, on which nothing is chosen. Each subject is scanned under one
# environment and relit in two others. eval_pooled pools each split's held-out images into
# results/evaluation/{validation,test}/table.md.
subjects: config/evaluation_subjects.tsv
