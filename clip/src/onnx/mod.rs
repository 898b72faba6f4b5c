//! The ONNX file below tract: decoding the protobuf through a window ([`read`]), helpers on its nodes and
//! attributes ([`proto`]), and the patch embedding's `Conv` written as a matmul before tract parses ([`patchify`]).

pub(crate) mod patchify;
pub(crate) mod proto;
pub(crate) mod read;
