"""Deployment: ONNX export of a latent agent (:mod:`mad.deploy.export`), an onnxruntime-and-numpy runtime with the
flight-controller interface (:mod:`mad.deploy.runtime`) and its closed loop in the simulator (:mod:`mad.deploy.fly`)."""
