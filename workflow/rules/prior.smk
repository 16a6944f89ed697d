# The universal relightable prior: one training rule over every training subject of the studio
# sheet, then its evaluation on the held-out subjects against two baselines. Checkpoints live
# in results/cache/prior_train (not an output: Snakemake deletes a failed job's outputs, the
# checkpoint must survive a kill so the rerun resumes). With prior_train.processes > 1 the step
# runs data-parallel under torchrun (gloo on CPU, NCCL on GPU).


rule prior_train:
    input:
        unpack(get_prior_inputs("train")),
    output:
        prior=directory("results/prior/train"),
    params:
        launcher=get_prior_launcher,
        subjects=get_prior_subject_args("train"),
        template=TEMPLATE_ARGS,
        preset=lookup(dpath="scale", within=config),
        gaussian_map=GAUSSIAN_MAP_ARGS,
        steps=lookup(dpath="prior_train/steps", within=config),
        batch_size=lookup(dpath="prior_train/batch_size", within=config),
        lr=lookup(dpath="prior_train/lr", within=config),
        checkpoint_every=lookup(dpath="prior_train/checkpoint_every", within=config),
        lr_final_fraction=lookup(dpath="prior_train/lr_final_fraction", within=config),
        ssim_weight=lookup(dpath="prior_train/ssim_weight", within=config),
        work="results/cache/prior_train",
    log:
        "logs/prior_train/train.log",
    benchmark:
        "results/benchmarks/prior_train/train.tsv"
    conda:
        ENV
    threads: max(config["threads"], config["prior_train"]["processes"])  # a core per data-parallel worker
    resources:
        gpu=lookup(dpath="prior_train/gpus", within=config),
    shell:
        "{params.launcher} --model-preset {params.preset} {params.gaussian_map} {params.subjects} {params.template} "
        "--steps {params.steps} --batch-size {params.batch_size} --lr {params.lr} "
        "--checkpoint-every {params.checkpoint_every} --lr-final-fraction {params.lr_final_fraction} "
        "--ssim-weight {params.ssim_weight} --work {params.work} "
        "--out {output.prior} --threads {threads} 2> {log}"


rule prior_evaluate:
    input:
        unpack(get_prior_inputs("heldout")),
        prior="results/prior/train",
    output:
        evaluation=report(
            directory("results/prior/evaluation"),
            patterns=["{figure,comparison|expression_transfer}.png"],
            caption="../report/prior_evaluation.rst",
            category="Universal prior",
        ),
    params:
        step=step_command("prior_evaluate"),
        subjects=get_prior_subject_args("heldout"),
    log:
        "logs/prior_evaluate/evaluate.log",
    benchmark:
        "results/benchmarks/prior_evaluate/evaluate.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --prior {input.prior} {params.subjects} --out {output.evaluation} "
        "--threads {threads} 2> {log}"
