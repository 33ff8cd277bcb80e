"""``vsmatch eval``: pose metrics (``metrics``), the runner that scores every method on the
same matches (``runner``), and its JSON report and table (``report``). The names below are the
package's interface (``from vsmatch import evaluate as ev; ev.evaluate_file(...)``).
"""
from vsmatch.evaluate.metrics import (AUC_THRESHOLDS, MAP_THRESHOLDS, GT_EPI_THRESHOLD, pose_errors,
                                      pose_auc, paired_auc_difference, accuracy_at, pose_map,
                                      precision_recall_f1, none_if_inf, median_or_inf, summarize_method)
from vsmatch.evaluate.report import (REPORT_VERSION, write_report, load_report, render_table)
from vsmatch.evaluate.calibration import (confidence_calibration, confidence_outcomes,
                                          plot_calibration, render_calibration)
from vsmatch.evaluate.runner import (DEFAULT_METHODS, parse_methods, needs_network, select_pairs,
                                     EvalSettings, PairEvaluator, INTRINSICS_MODES, focal_record,
                                     gt_inlier_mask, evaluate_pair, run_eval, build_report,
                                     resolve_distortion, evaluate_file)

__all__ = [
    "AUC_THRESHOLDS", "DEFAULT_METHODS", "confidence_calibration", "confidence_outcomes",
    "plot_calibration", "render_calibration", "EvalSettings", "GT_EPI_THRESHOLD", "INTRINSICS_MODES",
    "MAP_THRESHOLDS", "PairEvaluator", "REPORT_VERSION", "accuracy_at", "build_report", "evaluate_file",
    "evaluate_pair", "focal_record", "gt_inlier_mask", "load_report", "median_or_inf", "needs_network",
    "none_if_inf", "paired_auc_difference", "parse_methods", "pose_auc", "pose_errors", "pose_map",
    "precision_recall_f1", "render_table", "resolve_distortion", "run_eval", "select_pairs",
    "summarize_method", "write_report",
]
