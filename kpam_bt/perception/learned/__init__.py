"""Learned perception: a segmenter and per-category 3D keypoint networks with calibrated confidence.

inputs: the one preparation of network inputs shared by training and inference.
networks: the torch modules. votes: the decoding maths (vote means, spreads, integral regression).
calibration: Platt confidence, AUROC, ECE. checkpoint: safe save/load and model cards.
dataset / training / train_cmd: ``kpam-bt train``. segmenter / detector: the inference API.
"""
