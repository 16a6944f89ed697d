"""The mesh tracker's settings (``uravatar.tracking.fitting``): its stages, their steps and loss
weights, and the landmarks held out of the fit to check it."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from uravatar.tracking.position_maps import PositionMapSettings

STAGES = ("rigid", "identity", "expression")


# One point in each region of the face (brows, eyes, nose, mouth outline and opening): 10 of 68.
HELDOUT_LANDMARKS = (19, 24, 29, 33, 37, 44, 50, 58, 62, 66)


@dataclass(frozen=True)
class MeshTrackSettings:
    """Schedule and weights of the fit (tiny-preset defaults; 2 CPU cores in about a minute).

    Fields:
        stages: ("rigid", "identity", "expression"); a prefix of STAGES ("rigid" alone is the
            rigid-only baseline the tests compare against).
        iterations: {"rigid": 60, "identity": 120, "expression": 140} Adam steps per stage.
        batch_frames: 4; frames rendered per step (landmark and inside terms use every frame).
        render_scale: 0.5; resolution of the rendered silhouette and photometric images.
        texture_size: 128; UV texture fitted jointly for the photometric term.
        lr_pose: 2e-3; lr_identity: 0.05 (units of offset_scale); lr_decoder: 2e-3;
        lr_codes: 0.02; lr_texture: 0.03.
        w_landmarks: 1.0 (px²); w_contour_landmarks: 0.3 (jaw outline points slide along the
            cheek, so they count less); w_inside: 0.2; w_contour: 0.5; w_photometric: 2.0;
        w_laplacian_identity: 20.0, w_laplacian_expression: 50.0 (mm² of Laplacian; weaker
            lets brow raises fold rows of the grid over each other);
        w_identity_prior: 0.1 (mm²) pulls the identity offsets toward the template, as a
            morphable model's prior does: 2D terms alone trade depth for fit (a slightly wrong
            focal length bends the shape), which the prior keeps in check.
        w_code: 1e-3; w_code_temporal: 0.05; w_pose_prior: 0.1 (deg², mm²) on frames COLMAP
            registered and 0.01 elsewhere; w_pose_temporal: 0.05.
        huber_px: 2.0 pixel scale of the robust terms, at 180 px frame width (scales with it).
        min_confidence: 0.3 landmark confidence below which a point is ignored.
        seed: 0 batch sampling seed.
        contour_one_sided: False; True penalises only the rendered outline outside the person
            mask. A real person's mask holds hair (over the forehead, down the cheeks), which
            the template does not model: a two-sided contour term drags the skull out into the
            hair, folding flaps out of the forehead and cones over the crown (measured on the
            real selfie clips). One-sided, the mesh may sit inside the hair, as a head does.
        w_expression_prior: 0.0 (mm²): weight of the squared expression offsets beyond
            expression_free_mm (8 mm: a wide-open jaw moves the chin by about that much at the
            tiny template's scale). Real clips set it (for_landmark_source): without it the
            decoder explains pose and hair with centimetres of offset.
        heldout_landmarks: () uravatar-70 indices left out of the landmark term, so their
            reprojection measures the fit without having been fitted; real clips hold out
            HELDOUT_LANDMARKS (they have no ground truth to check the mesh against).
    """

    stages: tuple[str, ...] = STAGES
    iterations: dict[str, int] = field(
        default_factory=lambda: {"rigid": 60, "identity": 120, "expression": 140}
    )
    batch_frames: int = 4
    render_scale: float = 0.5
    texture_size: int = 128
    geometry: PositionMapSettings = PositionMapSettings()
    lr_pose: float = 2e-3
    lr_identity: float = 0.05
    lr_decoder: float = 2e-3
    lr_codes: float = 0.02
    lr_texture: float = 0.03
    w_landmarks: float = 1.0
    w_contour_landmarks: float = 0.3
    w_inside: float = 0.2
    w_contour: float = 0.5
    w_photometric: float = 2.0
    w_laplacian_identity: float = 20.0
    w_laplacian_expression: float = 50.0
    w_identity_prior: float = 0.1
    w_code: float = 1e-3
    w_code_temporal: float = 0.05
    w_pose_prior: float = 0.1
    w_pose_prior_free: float = 0.01
    w_pose_temporal: float = 0.05
    huber_px: float = 2.0
    min_confidence: float = 0.3
    seed: int = 0
    contour_one_sided: bool = False
    w_expression_prior: float = 0.0
    expression_free_mm: float = 8.0
    heldout_landmarks: tuple[int, ...] = ()

    def with_iterations_scale(self, scale: float) -> "MeshTrackSettings":
        """These settings with every stage's steps × `scale` (at least one; a stage of zero
        steps stays off): what each tracking stage's iterations_scale option means."""
        scaled = {k: max(1, round(v * scale)) if v else 0 for k, v in self.iterations.items()}
        return replace(self, iterations=scaled)

    def for_landmark_source(self, source: str) -> "MeshTrackSettings":
        """Detector landmarks (01_landmarks' ``mediapipe``) mean a real person: hair and glasses
        in the mask, a face the template matches less well (see contour_one_sided and
        w_expression_prior)."""
        if source != "mediapipe":
            return self
        return replace(
            self, contour_one_sided=True, w_expression_prior=0.5, heldout_landmarks=HELDOUT_LANDMARKS
        )

    def __post_init__(self) -> None:
        if tuple(self.stages) != STAGES[: len(self.stages)] or not self.stages:
            raise ValueError(f"stages must be a non-empty prefix of {STAGES}, got {self.stages}")
