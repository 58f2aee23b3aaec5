"""perception: the paper's bending-perception pipeline. Pure vision and learning:
NumPy, OpenCV and PyTorch; no MuJoCo, no Gymnasium."""
