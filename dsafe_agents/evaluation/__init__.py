"""Evaluation: the paper's handover metrics (Sec. IV-A) and the handover benchmark (Table III)."""
