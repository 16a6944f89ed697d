# 02_colmap: the capture mode first (orbit, still_camera, handheld: uravatar.capture.capture_mode;
# a still camera skips COLMAP), then structure from motion over the ingested frames (pycolmap), person masks from
# 01_landmarks per colmap.mask_mode, and the similarity into the metric head frame found from
# the triangulated neutral-orbit landmarks. One directory output written atomically by the
# step: model/ (COLMAP binary), alignment.json, cameras.json, report.json, preview.png,
# manifest.json (docs/phone_stages.md).


rule colmap:
    input:
        ingest="results/subjects/{subject}/00_ingest",
        landmarks="results/subjects/{subject}/01_landmarks",
    output:
        colmap=report(
            directory("results/subjects/{subject}/02_colmap"),
            patterns=["{figure,preview}.png"],
            caption="../report/capture_mode.rst",
            category="Phone scan",
            subcategory="{subject}",
        ),
    params:
        step=step_command("colmap"),
        mask_mode=lookup(dpath="colmap/mask_mode", within=config),
        template=TEMPLATE_ARGS,
    log:
        "logs/colmap/{subject}.log",
    benchmark:
        "results/benchmarks/colmap/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --ingest {input.ingest} "
        "--landmarks {input.landmarks} --mask-mode {params.mask_mode} "
        "{params.template} --out {output.colmap} --threads {threads} 2> {log}"
