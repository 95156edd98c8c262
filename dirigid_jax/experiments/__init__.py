"""The paper's experiments (Section V) on MuJoCo ground truth, one module per experiment."""
