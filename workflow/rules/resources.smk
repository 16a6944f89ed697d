# Shared resources, computed once and used by every subject: the template's UV atlas (xatlas, per
# template and UV size; results/resources/).


rule uv_atlas:
    output:
        atlas="results/resources/uv_atlas_{columns}x{rows}x{eyes}_{size}.npz",
        manifest="results/resources/uv_atlas_{columns}x{rows}x{eyes}_{size}.manifest.json",
    params:
        step=step_command("uv_atlas"),
    log:
        "logs/uv_atlas/{columns}x{rows}x{eyes}_{size}.log",
    benchmark:
        "results/benchmarks/uv_atlas/{columns}x{rows}x{eyes}_{size}.tsv"
    conda:
        ENV
    threads: 1
    shell:
        "{params.step} --template-columns {wildcards.columns} --template-rows {wildcards.rows} "
        "--eye-segments {wildcards.eyes} --size {wildcards.size} --out {output.atlas} "
        "--manifest {output.manifest} --threads {threads} 2> {log}"
