"""The simulated finger, independent of Gymnasium: model, chambers, cameras, ground truth."""
