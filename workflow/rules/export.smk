# Export of the personalized avatar (URAvatar Sec. 3.3, Fig. 1): 10_export (the avatar bundle,
# a baked 3DGS PLY, the guide mesh, the fitted environment, relit renders, turntable and driving
# videos, the browser viewer). Contracts: docs/export.md.


rule export:
    input:
        model="results/subjects/{subject}/09_finetune",
        uv="results/subjects/{subject}/06_uv",
        light_fit="results/subjects/{subject}/08_light_fit",
        driver_uv=get_export_driver_uv,
    output:
        export=report(
            directory("results/subjects/{subject}/10_export"),
            patterns=["{figure,relit|driving}.png"],
            caption="../report/relit_renders.rst",
            category="Avatar",
            subcategory="{subject}",
        ),
    params:
        step=step_command("export"),
        environments=lookup(dpath="export/environments", within=config),
        size=lookup(dpath="export/size", within=config),
        turntable_frames=lookup(dpath="export/turntable_frames", within=config),
        sweep_frames=lookup(dpath="export/sweep_frames", within=config),
        viewer_frames=lookup(dpath="export/viewer_frames", within=config),
    log:
        "logs/export/{subject}.log",
    benchmark:
        "results/benchmarks/export/{subject}.tsv"
    conda:
        ENV
    threads: lookup(dpath="threads", within=config)
    shell:
        "{params.step} --subject {wildcards.subject} --model {input.model} --uv {input.uv} "
        "--light-fit {input.light_fit} --driver-uv {input.driver_uv} "
        "--preset-environments {params.environments} --size {params.size} "
        "--turntable-frames {params.turntable_frames} --sweep-frames {params.sweep_frames} "
        "--viewer-frames {params.viewer_frames} --out {output.export} --threads {threads} 2> {log}"
