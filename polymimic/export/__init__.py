"""Shipping policies outside polymimic: ONNX export (:mod:`polymimic.export.onnx`)."""
