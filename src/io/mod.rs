//! Files in and out: atomic writes (temporary name, then rename), the 3DGS PLY layout, the outputs a
//! command owns, photos loaded upright (EXIF orientation), and stopping long work on Ctrl-C or SIGTERM.

pub mod atomic;
pub mod interrupt;
pub mod outputs;
pub mod photo;
pub mod ply;
