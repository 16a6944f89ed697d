# 03_head_pose: head -> camera pose and intrinsics of every ingested frame (PnP on the
# landmarks against the template, refined against the subject's triangulated landmarks,
# smoothed, COLMAP's cameras on the registered neutral frames), gaze per eye and the neck
# rotation. One directory output written atomically by the step: poses.npz, report.json,
# poses.png, manifest.json (docs/phone_stages.md).


rule head_pose:
    input:
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        colmap="results/subjects/{subject}/02_colmap",
    output:
        head_pose=directory("results/subjects/{subject}/03_head_pose"),
    params:
        step=step_command("head_pose"),
        template=TEMPLATE_ARGS,
        min_frames=lookup(dpath="ingest/min_frames", within=config),
    log:
        "logs/head_pose/{subject}.log",
    benchmark:
        "results/benchmarks/head_pose/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --colmap {input.colmap} "
        "{params.template} --min-frames {params.min_frames} "
        "--out {output.head_pose} --threads {threads} 2> {log}"
