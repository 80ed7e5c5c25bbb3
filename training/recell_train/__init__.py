"""recell training: learning and ONNX export of the ReCell model.

Python owns only learning and export; every data format (audio features, text
features, BVH, rotations) is computed by the `recell` binary.
"""
