//! Embedded ONNX Runtime policy backend.
