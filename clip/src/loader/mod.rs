//! Loading a model: the encoder (read, rewrite, optimise, run) and CLIP's preprocessing of an image.

pub mod encoder;
pub mod preprocess;
