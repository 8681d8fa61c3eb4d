"""The one set of architecture defaults: the networks' constructors, ``learning.model.ModelSettings`` and the
run config (``hybrid.config``) all take their default values from here (DESIGN.md, "What the paper leaves
open")."""

NUM_BINS = 96  # fronto-parallel cost-volume planes
BIN_SPACING = "linear"  # "linear" or "inverse"
D_MIN_INIT = 10.0  # mm: start of the learned cost-volume range (a plausible endoscopic range)
D_MAX_INIT = 150.0
MIN_DEPTH = 0.5  # mm: the decoders' fixed disparity -> depth range
MAX_DEPTH = 300.0
RANGE_MOMENTUM = 0.99  # EMA of the learned range
TRANSLATION_SCALE = 100.0  # PoseNet: mm per unit of its (0.01-scaled) raw translation output
PATCH_STRIDE = 2  # the fixed 3x3 pattern's stride (P2Net)
CORRELATION_WINDOW = 9  # self-correlation window of the offset generator
MATCHING = "learned"  # the cost volume's features: "learned" (ManyDepth) or "gradients" (light-insensitive)
COST_AGGREGATION = 1  # window (feature pixels) the cost volume is averaged over before the encoder; 1 = none
MATCHING_STRIDE = 4  # the cost volume's resolution: 1/4 (ManyDepth) or 1/2 (gradient features only)
COST_NORMALISATION = "none"  # "none" (ManyDepth) or "standardise" (per pixel over the planes)
