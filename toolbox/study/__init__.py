"""The paper's case study: DirectCP vs JIST on the 18-D scenario, tables and figures."""

from toolbox.study.case_study import FULL, QUICK, StudyResult, StudySettings, run_study

__all__ = ["FULL", "QUICK", "StudyResult", "StudySettings", "run_study"]
