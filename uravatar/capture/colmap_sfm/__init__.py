"""Stage 02_colmap: structure from motion over the ingested frames with pycolmap, and the
similarity that puts the model into the metric head frame.

The stage's library entry is ``pipeline.reconstruct`` (what the step calls); it runs, in order
(:func:`run_sfm`, :func:`landmark_bundle_adjustment`, then :func:`align_to_template`):

1. COLMAP masks (:func:`colmap_mask`) from the 01_landmarks person masks, per
   :data:`MASK_MODES`: ``static`` (default) keeps everything in the neutral orbit, where the
   head is as still as the room, but the silhouette band (features there straddle two
   depths), and ignores the (dilated) person in the other segments,
   where the face and neck move; ``head`` keeps only the (eroded) person in the neutral orbit
   and ignores the other segments entirely (they then do not register; 03_head_pose tracks
   them by PnP); ``none`` keeps every pixel.
2. SIFT features (``pycolmap.extract_features``; Lowe, IJCV 2004) with one shared camera
   (``CameraMode.SINGLE``, SIMPLE_RADIAL by default; a phone video has one lens and one zoom),
   its focal length initialised from the ingest's provided intrinsics when there are any,
   else at ``SfmSettings.focal_length_factor`` × the longer image side.
3. Matching of a video (``SfmSettings.pairing``): COLMAP's sequential matcher links each
   frame to the next ``sequential_overlap`` frames; loop closure, which COLMAP does with a
   pretrained vocabulary tree we do not have offline, is done either by exhaustive matching
   (captures of at most ``exhaustive_max_frames`` frames: every pair of an orbit is tried,
   so frames far apart in time but close on the orbit are matched for certain), or, for
   longer captures, by sequential matching with COLMAP's own loop detection against a
   vocabulary tree built from this capture's descriptors (``pycolmap.VisualIndex``,
   Nistér & Stewénius, CVPR 2006; Schönberger et al., ACCV 2016).
4. Incremental mapping (``pycolmap.incremental_mapping``; Schönberger & Frahm, "Structure-
   from-Motion Revisited", CVPR 2016) with the shared intrinsics (focal length and
   distortion; principal point optional) refined by bundle adjustment; the largest model
   is kept and refined once more (:func:`refine_model`: tighter outlier filtering and a
   robust global bundle adjustment), then with the neutral orbit's landmarks as extra,
   orbit-long tracks (:func:`landmark_bundle_adjustment`).
5. Alignment to the head frame: the uravatar-70 landmarks of the registered neutral frames
   are triangulated (:mod:`uravatar.capture.triangulation`) and mapped by a robust
   similarity onto the template's 68 skin landmarks.

Pixel conventions: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), OpenCV and
the rest of uravatar at (0, 0). Landmarks get +0.5 before COLMAP unprojects them and
``cameras.json`` gives OpenCV intrinsics (cx, cy − 0.5).
"""
