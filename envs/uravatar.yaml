# The environment every rule names with `conda:` (`snakemake --sdm conda`).
# The CPU build of torch comes from PyTorch's CPU index so conda users do not pull CUDA.
name: uravatar
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python=3.11
  - pip
  - pip:
      - --extra-index-url https://download.pytorch.org/whl/cpu
      - torch==2.13.0
      - numpy==2.2.6
      - scipy==1.17.1
      - pandas==3.1.2
      - PyYAML==6.0.4
      - jsonschema==4.26.0
      - opencv-contrib-python-headless==4.12.0.88
      - OpenEXR==3.5.3
      - colour-science==0.4.7
      - trimesh==5.2.4
      - matplotlib==3.11.2
      - pillow==13.0.0
      - tqdm==4.70.1
      - pycolmap==4.2.1
      - rawpy==0.28.0
      - xatlas==0.0.11
      - absl-py==2.5.1
      - attrs==26.1.0
      - flatbuffers==25.12.19
      - protobuf==4.25.9
      # mediapipe declares jax, sounddevice and GUI OpenCV as dependencies; the venv set-up
      # installs it --no-deps (requirements-nodeps.txt). Here pip resolves them normally.
      - mediapipe==0.10.14
