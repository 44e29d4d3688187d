"""Deployment: ONNX export of a latent agent (:mod:`mad.deploy.export`), the flight-controller interface
(:mod:`mad.deploy.interface`), an onnxruntime-only runtime (:mod:`mad.deploy.runtime`) and its closed loop in the
simulator (:mod:`mad.deploy.fly`)."""
