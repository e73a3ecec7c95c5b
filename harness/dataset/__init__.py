"""The dataset stage: VLN-NF construction by rewrite-and-verify (paper, section 3.2).

``build_dataset`` reads a world's REVERIE splits, classifies each instruction's landmark cue
with the LLM (reference protocol), builds the reference paths and applies the coverage filter,
then asks the rewriter for an absent-but-plausible replacement target that the verifier checks
over every view of the target room, blacklisting and resampling on detection. It writes the
paired FOUND/NF dataset with its filtering report, statistics, distribution-shift table and
audit sample (``output``). The ``harness build-dataset`` command is ``harness.cli.dataset``.
"""

from harness.dataset.build import (
    DATASET_FORMAT,
    DROP_RULES,
    FILTER_OF_RULE,
    REJECTION_CAUSES,
    Attempt,
    BuildConfig,
    BuildError,
    DatasetEntry,
    Drop,
    SplitResult,
    WorldLike,
    build_split,
)
from harness.dataset.output import (
    OutputError,
    audit_sample,
    distribution_shift,
    stats_rows,
    write_build,
)
from harness.dataset.run import BuildSummary, build_dataset
from harness.dataset.shift import (
    SHIFT_MEASURES,
    ShiftRow,
    cosine_similarity,
    instruction_words,
    jaccard_top_k,
    js_divergence,
    rank_average,
    shift_row,
    spearman_rho,
    spearman_top_k,
    top_k,
    total_variation,
)
from harness.dataset.target import (
    TargetSpan,
    avoid_conflict,
    check_rewrite,
    find_target,
    head_word,
    normalize_candidate,
    object_phrase,
    singular,
)
from harness.dataset.verify import (
    DEFAULT_THRESHOLD,
    AnnotationVerifier,
    PerceptionVerifier,
    ScriptedVerifier,
    Verdict,
    Verifier,
    perception_verifier,
    verify_absent,
)

__all__ = [
    "DATASET_FORMAT", "DEFAULT_THRESHOLD", "DROP_RULES", "FILTER_OF_RULE", "REJECTION_CAUSES",
    "SHIFT_MEASURES", "AnnotationVerifier", "Attempt", "BuildConfig", "BuildError",
    "BuildSummary", "DatasetEntry", "Drop", "OutputError", "PerceptionVerifier",
    "ScriptedVerifier", "ShiftRow", "SplitResult", "TargetSpan", "Verdict", "Verifier",
    "WorldLike", "audit_sample", "avoid_conflict", "build_dataset",
    "build_split", "check_rewrite", "cosine_similarity", "distribution_shift", "find_target",
    "head_word", "instruction_words", "jaccard_top_k", "js_divergence", "normalize_candidate",
    "object_phrase", "perception_verifier", "rank_average", "shift_row", "singular",
    "spearman_rho", "spearman_top_k", "stats_rows", "top_k", "total_variation", "verify_absent",
    "write_build",
]
