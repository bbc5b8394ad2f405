//! Settings loading and `--config`.

use std::path::{Path, PathBuf};

use control::Settings;

use crate::Fail;

/// `--config PATH` (default `config/paper.toml`): the settings file (flatten
/// it into a binary's clap parser with `#[command(flatten)]`).
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArg {
    /// Settings file (TOML; every key required).
    #[arg(long, value_name = "PATH", default_value = "config/paper.toml")]
    pub config: PathBuf,
}

/// Reads and validates the settings file: a file that cannot be read, does
/// not parse or does not validate is bad input (status 2), its message naming
/// the file and the field.
pub fn load_settings(path: &Path) -> Result<Settings, Fail> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| Fail::bad_input(format!("cannot read config {}: {e}", path.display())))?;
    Settings::from_toml_str(&text).map_err(|e| Fail::bad_input(format!("{}: {e}", path.display())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Exit;

    #[test]
    fn a_missing_file_and_a_bad_field_are_bad_input_naming_them() {
        let missing = load_settings(Path::new("/nonexistent/no-such.toml")).unwrap_err();
        assert_eq!(missing.exit, Exit::BadInput);
        assert!(
            missing
                .message
                .contains("cannot read config /nonexistent/no-such.toml")
        );
        let dir = std::env::temp_dir().join(format!("app-settings-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("bad.toml");
        std::fs::write(&path, "[sampling\n").unwrap();
        let bad = load_settings(&path).unwrap_err();
        assert_eq!(bad.exit, Exit::BadInput);
        assert!(
            bad.message.starts_with(&format!("{}: ", path.display())),
            "{}",
            bad.message
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_paper_settings_load() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/paper.toml");
        let settings = load_settings(&path).unwrap();
        assert_eq!(settings.sampling.fs_hz, 20_000.0);
    }
}
