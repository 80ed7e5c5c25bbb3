//! Where recell finds the files it ships with (the default model, the web
//! page): beside the binary when it is installed, else in the source tree it
//! was built from.

use std::path::{Path, PathBuf};

/// `relative` beside the running binary, then in the source tree, in the
/// order to try them.
pub fn candidates(relative: &str) -> Vec<PathBuf> {
    let beside_binary = std::env::current_exe()
        .ok()
        .and_then(|exe| exe.parent().map(|dir| dir.join(relative)));
    let source_tree = Path::new(env!("CARGO_MANIFEST_DIR")).join(relative);
    beside_binary.into_iter().chain([source_tree]).collect()
}
