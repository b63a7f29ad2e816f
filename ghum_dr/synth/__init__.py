"""Synthetic datasets: sampled GHUM bodies rendered with every label a model gives for free.

    from ghum_dr.synth import generate, SynthConfig
    summary = generate("out/synth", n=100, seed=0, config={"image_size": 256}, workers=2)

Per sample (see :mod:`ghum_dr.synth.writer` for the folder layout): sRGB image, person mask,
part labels (indexed PNG), depth and normals (float32 EXR), 2D keypoints in the detector
conventions (``ghum_dr.keypoints/1``) and 3D keypoints, camera (``ghum_dr.cameras/1``) and
model parameters (``ghum_dr.params/1``). Every sample is a function of (seed, index) alone
(:mod:`ghum_dr.synth.sample`), so runs resume, and 1 worker, K processes or a Ray cluster
(:mod:`ghum_dr.synth.ray_backend`) write byte-identical files. Command line:
``ghum-dr synth`` (:mod:`ghum_dr.synth.cli`).
"""
from ghum_dr.synth.config import ConfigError, SynthConfig
from ghum_dr.synth.dataset import DatasetError, Summary, generate, read_manifest
from ghum_dr.synth.sample import Sample, draw_sample
from ghum_dr.synth.worker import SampleWorker

__all__ = ["generate", "SynthConfig", "ConfigError", "DatasetError", "Summary", "read_manifest",
           "Sample", "draw_sample", "SampleWorker"]
