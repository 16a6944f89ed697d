# 06_uv: T_mean from the de-lit frames, coverage, G_mean and per-frame ΔG in the template's UV
# atlas (resources.smk).
# uv_unwrap writes one directory atomically: t_mean.exr/.png, coverage.png, weight.exr,
# face_region.png, g_mean.exr/.png, delta_g.npz/.png, atlas.npz, manifest.json
# (docs/appearance_stages.md).


rule uv_unwrap:
    input:
        landmarks="results/subjects/{subject}/01_landmarks",
        mesh_track="results/subjects/{subject}/04_mesh_track",
        albedo="results/subjects/{subject}/05_albedo",
        atlas=get_uv_atlas,
    output:
        uv=report(
            directory("results/subjects/{subject}/06_uv"),
            patterns=["{figure,t_mean|coverage}.png"],
            caption="../report/albedo_uv.rst",
            category="Phone scan",
            subcategory="{subject}",
        ),
    params:
        step=step_command("uv_unwrap"),
        template_columns=PRESET.template_columns,
        template_rows=PRESET.template_rows,
        eye_segments=PRESET.eye_segments,
        uv_size=PRESET.texture_size,
        prior_uv_size=PRIOR_MAP_SIZE,
    log:
        "logs/uv_unwrap/{subject}.log",
    benchmark:
        "results/benchmarks/uv_unwrap/{subject}.tsv"
    conda:
        ENV
    threads: 1  # the step runs torch on one thread (faster than two on shared cores)
    shell:
        "{params.step} --subject {wildcards.subject} --landmarks {input.landmarks} "
        "--mesh-track {input.mesh_track} --albedo {input.albedo} --atlas {input.atlas} "
        "--template-columns {params.template_columns} --template-rows {params.template_rows} "
        "--eye-segments {params.eye_segments} --uv-size {params.uv_size} "
        "--prior-uv-size {params.prior_uv_size} --out {output.uv} --threads {threads} 2> {log}"
