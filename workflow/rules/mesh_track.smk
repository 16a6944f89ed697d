# 04_mesh_track: PiCA-style tracking of the guide mesh (UV position maps from an identity map
# and per-frame expression codes, fitted by inverse rendering: landmarks, silhouette,
# photometric, Laplacian and temporal terms; rigid -> identity -> expression). One directory
# output written atomically by the step: tracking.npz, neutral.glb, texture.png, overlay.png,
# loss.png, loss.csv, report.json, manifest.json (docs/phone_stages.md).


rule mesh_track:
    input:
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        head_pose="results/subjects/{subject}/03_head_pose",
    output:
        mesh_track=report(
            directory("results/subjects/{subject}/04_mesh_track"),
            patterns=["{figure,overlay|loss}.png"],
            caption="../report/mesh_track_overlay.rst",
            category="Phone scan",
            subcategory="{subject}",
        ),
    params:
        step=step_command("mesh_track"),
        template=TEMPLATE_ARGS,
        iterations_scale=lookup(dpath="mesh_track/iterations_scale", within=config),
        min_frames=lookup(dpath="ingest/min_frames", within=config),
    log:
        "logs/mesh_track/{subject}.log",
    benchmark:
        "results/benchmarks/mesh_track/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --head-pose {input.head_pose} "
        "{params.template} --iterations-scale {params.iterations_scale} "
        "--min-frames {params.min_frames} --out {output.mesh_track} --threads {threads} 2> {log}"
