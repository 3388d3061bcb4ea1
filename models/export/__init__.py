"""ONNX export of trained networks (installed as ``svbrdf_tool.export``; needs the ``train`` extra)."""
