# Self-reenactment of real captures (eval_real; no ground truth): frames held out of light fit,
# finetune and the baseline, rendered from their own tracked state, ours against the baseline.
#
# Table 1 of URAvatar (environment relighting of phone-captured subjects, Sec. 4): the
# FLARE-style mesh baseline fitted to the phone scan (11_baseline_flare; reads no ground truth) and
# the evaluation of ours (09_finetune, plus the zero-shot prior as an extra row) against it on
# the held-out relighting captures (eval; reads the synthetic world's ground truth). Contracts:
# docs/evaluate.md.


rule baseline_fit:
    input:
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        head_pose="results/subjects/{subject}/03_head_pose",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        uv="results/subjects/{subject}/06_uv",
        light_init="results/subjects/{subject}/07_light_init",
    output:
        baseline=directory("results/subjects/{subject}/11_baseline_flare"),
    params:
        step=step_command("baseline_fit"),
        template=TEMPLATE_ARGS,
        iterations=lookup(dpath="baseline_fit/iterations", within=config),
        frames=lookup(dpath="baseline_fit/frames", within=config),
        hold_out=hold_out_reenactment,
    log:
        "logs/baseline_fit/{subject}.log",
    benchmark:
        "results/benchmarks/baseline_fit/{subject}.tsv"
    conda:
        ENV
    threads: 1  # the step runs torch on one thread
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} --mesh-track {input.mesh_track} "
        "--uv {input.uv} --light-init {input.light_init} {params.template} "
        "--iterations {params.iterations} --frames {params.frames} {params.hold_out} --out {output.baseline} --threads {threads} 2> {log}"


rule evaluate:
    input:
        model="results/subjects/{subject}/09_finetune",
        zero_shot="results/prior/train",
        baseline="results/subjects/{subject}/11_baseline_flare",
        ingest="results/subjects/{subject}/00_ingest",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        uv="results/subjects/{subject}/06_uv",
        light_fit="results/subjects/{subject}/08_light_fit",
        heldout="results/synthetic/phone/{subject}/heldout",
        truth="results/synthetic/phone/{subject}/ground_truth",
    output:
        evaluation=report(
            directory("results/subjects/{subject}/12_eval"),
            patterns=["{figure,comparison|table}.{ext,png|csv}"],
            caption="../report/evaluation.rst",
            category="Evaluation",
            subcategory="{subject}",
        ),
    params:
        step=step_command("evaluate"),
        iterations_scale=lookup(dpath="mesh_track/iterations_scale", within=config),
    log:
        "logs/evaluate/{subject}.log",
    benchmark:
        "results/benchmarks/evaluate/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --model {input.model} "
        "--zero-shot-model {input.zero_shot} --baseline {input.baseline} --ingest {input.ingest} "
        "--mesh-track {input.mesh_track} --uv {input.uv} --light-fit {input.light_fit} "
        "--heldout {input.heldout} --truth {input.truth} --iterations-scale {params.iterations_scale} "
        "--out {output.evaluation} --threads {threads} 2> {log}"


rule eval_pooled:
    input:
        evaluations=lambda wildcards: [f"results/subjects/{s}/12_eval" for s in evaluated_subjects(wildcards.split)],
    output:
        pooled=report(
            directory("results/evaluation/{split}"),
            patterns=["table.csv"],
            caption="../report/evaluation.rst",
            category="Evaluation",
            subcategory="pooled {split}",
        ),
    params:
        step=step_command("eval_pooled"),
        evaluations=lambda wildcards: " ".join(
            f"--eval {s}=results/subjects/{s}/12_eval" for s in evaluated_subjects(wildcards.split)
        ),
    log:
        "logs/eval_pooled/{split}.log",
    conda:
        ENV
    threads: 1
    wildcard_constraints:
        split="validation|test",
    shell:
        "{params.step} --split {wildcards.split} {params.evaluations} --out {output.pooled} --threads {threads} 2> {log}"


rule eval_real:
    input:
        model="results/subjects/{subject}/09_finetune",
        zero_shot="results/prior/train",
        baseline="results/subjects/{subject}/11_baseline_flare",
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        head_pose="results/subjects/{subject}/03_head_pose",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        uv="results/subjects/{subject}/06_uv",
        light_init="results/subjects/{subject}/07_light_init",
        light_fit="results/subjects/{subject}/08_light_fit",
    output:
        evaluation=report(
            directory("results/subjects/{subject}/12_eval_real"),
            patterns=["{figure,comparison|table}.{ext,png|csv}"],
            caption="../report/eval_real.rst",
            category="Evaluation",
            subcategory="{subject}",
        ),
    params:
        step=step_command("eval_real"),
    log:
        "logs/eval_real/{subject}.log",
    benchmark:
        "results/benchmarks/eval_real/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --model {input.model} "
        "--zero-shot-model {input.zero_shot} --baseline {input.baseline} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} --mesh-track {input.mesh_track} "
        "--uv {input.uv} --light-init {input.light_init} --light-fit {input.light_fit} "
        "--out {output.evaluation} --threads {threads} 2> {log}"
