# 05_albedo: one albedo shared by every tracked frame and per-frame SH light in the head frame
# (URAvatar Sec. 3.2.6 by inverse rendering; the light is one shared SH on the neutral orbit),
# the frames de-lit. One directory output written atomically by the step: albedo/, shading/,
# lighting.npz, vertex_albedo.npz, albedo_sheet.png, manifest.json (docs/appearance_stages.md).


rule albedo:
    input:
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
        mesh_track="results/subjects/{subject}/04_mesh_track",
    output:
        albedo=directory("results/subjects/{subject}/05_albedo"),
    params:
        step=step_command("albedo"),
        template=TEMPLATE_ARGS,
        min_frames=lookup(dpath="ingest/min_frames", within=config),
    log:
        "logs/albedo/{subject}.log",
    benchmark:
        "results/benchmarks/albedo/{subject}.tsv"
    conda:
        ENV
    threads: 1  # the step runs torch on one thread (faster than two on shared cores)
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --mesh-track {input.mesh_track} "
        "{params.template} --min-frames {params.min_frames} "
        "--out {output.albedo} --threads {threads} 2> {log}"
