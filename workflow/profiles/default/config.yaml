# Local runs. Snakemake picks this profile up automatically.
cores: all
printshellcmds: true
rerun-incomplete: true
show-failed-logs: true
