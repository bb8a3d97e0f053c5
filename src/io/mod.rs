//! Files in and out: atomic writes (temporary name, then rename) and the 3DGS PLY layout.

pub mod atomic;
pub mod outputs;
pub mod ply;
