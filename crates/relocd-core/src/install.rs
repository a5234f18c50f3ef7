//! Where relocd finds its own files. Two layouts, found from the running binary rather than
//! compiled in, so that a binary copied or installed elsewhere never reads the build machine's
//! checkout:
//!
//! | file | source checkout | installed under `PREFIX` (`/usr` for the package) |
//! |---|---|---|
//! | binary | `target/release/relocd` | `PREFIX/bin/relocd` |
//! | descriptor models | `build/models/` | `PREFIX/share/relocd/models/` |
//! | SITL textures, stand-in, missions | `build/textures/`, `sitl/`, `missions/` | `PREFIX/share/relocd/{textures,sitl,missions}/` |
//! | default parameters | `params/default.yaml` | `/etc/relocd/relocd.yaml` |
//! | state (overrides, maps) | `$XDG_STATE_HOME/relocd` or `~/.local/state/relocd` | `/var/lib/relocd` |
//! | SITL render cache | `build/sitl/cache` | `$XDG_CACHE_HOME/relocd` or `~/.cache/relocd` |
//! | Python of the SITL stand-in | `.venv/bin/python` | `python3` on `PATH` |
//!
//! `RELOCD_DATA_DIR` (shared files, in the installed layout), `RELOCD_CONFIG_DIR` (holding
//! `relocd.yaml`), `RELOCD_STATE_DIR` and `RELOCD_PYTHON` override each row; `PREFIX/../etc`
//! and `PREFIX/../var` are used when `PREFIX` ends in `usr`, `PREFIX/etc` and `PREFIX/var`
//! otherwise, so an unpacked package (`dpkg-deb -x pkg.deb ROOT`) finds its own files in ROOT.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The descriptor network the parameters name when `descriptor.model_path` is empty.
pub const DEFAULT_MODEL_FILE: &str = "relocd_netvlad_512.onnx";

/// Why a file is where it is: printed beside it by `relocd run`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Origin {
    /// An environment variable named it.
    Env(&'static str),
    /// The source checkout the binary was built in (found above the binary).
    Checkout,
    /// The install prefix the binary sits in.
    Prefix,
    /// The compiled-in prefix `/usr`: neither a checkout nor a prefix holding relocd's shared
    /// files was found around the binary.
    DefaultPrefix,
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::Env(v) => write!(f, "${v}"),
            Origin::Checkout => f.write_str("source checkout"),
            Origin::Prefix => f.write_str("install prefix"),
            Origin::DefaultPrefix => f.write_str("default prefix /usr"),
        }
    }
}

/// The folders and files of one layout, each with its origin.
#[derive(Clone, Debug)]
pub struct Layout {
    /// The checkout, when the binary runs from one (model tooling needs it).
    pub checkout: Option<PathBuf>,
    pub models_dir: (PathBuf, Origin),
    pub textures_dir: (PathBuf, Origin),
    pub standin_script: (PathBuf, Origin),
    pub missions_dir: (PathBuf, Origin),
    /// The parameters `relocd run` and `relocd params check` read when given none.
    pub default_params: (PathBuf, Origin),
    /// The state folder used when neither `--state-dir` nor `$STATE_DIRECTORY` name one.
    pub state_dir: (PathBuf, Origin),
    pub cache_dir: (PathBuf, Origin),
    pub python: (PathBuf, Origin),
}

/// Install prefix of the binaries that find neither a checkout nor a prefix of their own.
const DEFAULT_PREFIX: &str = "/usr";

/// The layout of this process (found once).
pub fn layout() -> &'static Layout {
    static LAYOUT: OnceLock<Layout> = OnceLock::new();
    LAYOUT.get_or_init(|| {
        let exe = std::env::current_exe()
            .ok()
            .and_then(|e| e.canonicalize().ok());
        find(exe.as_deref(), &|k| {
            std::env::var_os(k)
                .filter(|v| !v.is_empty())
                .map(PathBuf::from)
        })
    })
}

/// A checkout of this project: `Cargo.toml`, `src/main.rs` and `params/default.yaml`.
fn is_checkout(dir: &Path) -> bool {
    dir.join("Cargo.toml").is_file()
        && dir.join("src/main.rs").is_file()
        && dir.join("params/default.yaml").is_file()
}

/// The layout for a binary at `exe`, with environment lookups through `env`.
fn find(exe: Option<&Path>, env: &dyn Fn(&str) -> Option<PathBuf>) -> Layout {
    // `PREFIX/bin/relocd` with `PREFIX/share/relocd` beside it.
    let prefix = exe
        .and_then(Path::parent)
        .filter(|bin| bin.file_name().is_some_and(|n| n == "bin"))
        .and_then(Path::parent)
        .filter(|p| p.join("share/relocd").is_dir())
        .map(Path::to_path_buf);
    let checkout = exe
        .and_then(|e| e.ancestors().skip(1).find(|d| is_checkout(d)))
        .map(Path::to_path_buf)
        // `cargo run` and `cargo test` name the checkout even when the target folder is
        // elsewhere; an installed binary ignores it.
        .or_else(|| env("CARGO_MANIFEST_DIR").filter(|d| prefix.is_none() && is_checkout(d)));
    let over = |var: &'static str, default: (PathBuf, Origin)| match env(var) {
        Some(p) => (p, Origin::Env(var)),
        None => default,
    };
    let home = env("HOME");
    let xdg = |var: &str, under_home: &str| {
        env(var)
            .or_else(|| home.as_ref().map(|h| h.join(under_home)))
            .map(|d| d.join("relocd"))
            .unwrap_or_else(|| std::env::temp_dir().join("relocd"))
    };
    let share_env = env("RELOCD_DATA_DIR");
    // A shared file: under `$RELOCD_DATA_DIR` in the installed layout, else where the
    // checkout or the prefix keeps it.
    let shared = |in_share: &str, default: (PathBuf, Origin)| match &share_env {
        Some(d) => (d.join(in_share), Origin::Env("RELOCD_DATA_DIR")),
        None => default,
    };
    let config_env =
        env("RELOCD_CONFIG_DIR").map(|d| (d.join("relocd.yaml"), Origin::Env("RELOCD_CONFIG_DIR")));
    if let Some(c) = checkout {
        let at = |p: &str| (c.join(p), Origin::Checkout);
        return Layout {
            models_dir: shared("models", at("build/models")),
            textures_dir: shared("textures", at("build/textures")),
            standin_script: shared("sitl/fc_standin.py", at("sitl/fc_standin.py")),
            missions_dir: shared("missions", at("missions")),
            default_params: config_env.unwrap_or_else(|| at("params/default.yaml")),
            state_dir: over(
                "RELOCD_STATE_DIR",
                (xdg("XDG_STATE_HOME", ".local/state"), Origin::Checkout),
            ),
            cache_dir: at("build/sitl/cache"),
            python: over("RELOCD_PYTHON", at(".venv/bin/python")),
            checkout: Some(c),
        };
    }
    let (prefix, origin) = match prefix {
        Some(p) => (p, Origin::Prefix),
        None => (PathBuf::from(DEFAULT_PREFIX), Origin::DefaultPrefix),
    };
    // FHS: `/usr` keeps its configuration in `/etc` and its state in `/var`.
    let root = match prefix.file_name() {
        Some(n) if n == "usr" => prefix.parent().unwrap_or(&prefix).to_path_buf(),
        _ => prefix.clone(),
    };
    let share = prefix.join("share/relocd");
    let at = |p: &str| (share.join(p), origin.clone());
    Layout {
        checkout: None,
        models_dir: shared("models", at("models")),
        textures_dir: shared("textures", at("textures")),
        standin_script: shared("sitl/fc_standin.py", at("sitl/fc_standin.py")),
        missions_dir: shared("missions", at("missions")),
        default_params: config_env
            .unwrap_or_else(|| (root.join("etc/relocd/relocd.yaml"), origin.clone())),
        state_dir: over(
            "RELOCD_STATE_DIR",
            (root.join("var/lib/relocd"), origin.clone()),
        ),
        cache_dir: (xdg("XDG_CACHE_HOME", ".cache"), origin.clone()),
        python: over("RELOCD_PYTHON", (PathBuf::from("python3"), origin)),
    }
}

impl Layout {
    /// The shipped descriptor model (what an empty `descriptor.model_path` means).
    pub fn default_model(&self) -> (PathBuf, Origin) {
        (
            self.models_dir.0.join(DEFAULT_MODEL_FILE),
            self.models_dir.1.clone(),
        )
    }

    /// The checkout, or an error saying that `what` needs one.
    pub fn require_checkout(&self, what: &str) -> Result<&Path, String> {
        self.checkout.as_deref().ok_or_else(|| {
            format!("{what} needs a source checkout of relocd (this binary runs from an install)")
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env_of(vars: &[(&str, &Path)]) -> impl Fn(&str) -> Option<PathBuf> {
        let m: HashMap<String, PathBuf> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_path_buf()))
            .collect();
        move |k| m.get(k).cloned()
    }

    fn touch(p: &Path) {
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, "").unwrap();
    }

    #[test]
    fn a_binary_in_a_checkout_uses_the_checkout() {
        let d = tempfile::tempdir().unwrap();
        let c = d.path().join("relocd");
        for f in ["Cargo.toml", "src/main.rs", "params/default.yaml"] {
            touch(&c.join(f));
        }
        let exe = c.join("target/release/relocd");
        let home = d.path().join("home");
        let l = find(Some(&exe), &env_of(&[("HOME", &home)]));
        assert_eq!(l.checkout.as_deref(), Some(c.as_path()));
        assert_eq!(
            l.default_model().0,
            c.join("build/models").join(DEFAULT_MODEL_FILE)
        );
        assert_eq!(l.default_params.0, c.join("params/default.yaml"));
        assert_eq!(l.state_dir.0, home.join(".local/state/relocd"));
        assert_eq!(l.python.0, c.join(".venv/bin/python"));
        // The shared files can be pointed elsewhere without leaving the checkout.
        let share = d.path().join("share");
        let l = find(Some(&exe), &env_of(&[("RELOCD_DATA_DIR", &share)]));
        assert_eq!(
            l.models_dir,
            (share.join("models"), Origin::Env("RELOCD_DATA_DIR"))
        );
    }

    #[test]
    fn an_installed_binary_uses_its_prefix_and_never_a_checkout_named_by_cargo() {
        let d = tempfile::tempdir().unwrap();
        let root = d.path();
        std::fs::create_dir_all(root.join("usr/share/relocd")).unwrap();
        let exe = root.join("usr/bin/relocd");
        // A checkout that cargo named for a test run is not used by an installed binary.
        let c = root.join("checkout");
        for f in ["Cargo.toml", "src/main.rs", "params/default.yaml"] {
            touch(&c.join(f));
        }
        let l = find(Some(&exe), &env_of(&[("CARGO_MANIFEST_DIR", &c)]));
        assert_eq!(l.checkout, None);
        assert_eq!(
            l.default_model(),
            (
                root.join("usr/share/relocd/models")
                    .join(DEFAULT_MODEL_FILE),
                Origin::Prefix
            )
        );
        assert_eq!(l.default_params.0, root.join("etc/relocd/relocd.yaml"));
        assert_eq!(l.state_dir.0, root.join("var/lib/relocd"));
        assert_eq!(l.python.0, PathBuf::from("python3"));
        let etc = root.join("conf");
        let l = find(Some(&exe), &env_of(&[("RELOCD_CONFIG_DIR", &etc)]));
        assert_eq!(
            l.default_params,
            (etc.join("relocd.yaml"), Origin::Env("RELOCD_CONFIG_DIR"))
        );
    }

    #[test]
    fn a_binary_found_nowhere_falls_back_to_the_usr_prefix() {
        let d = tempfile::tempdir().unwrap();
        let l = find(Some(&d.path().join("relocd")), &env_of(&[]));
        assert_eq!(l.checkout, None);
        assert_eq!(
            l.default_model().0,
            PathBuf::from("/usr/share/relocd/models").join(DEFAULT_MODEL_FILE)
        );
        assert_eq!(l.default_params.0, PathBuf::from("/etc/relocd/relocd.yaml"));
        assert_eq!(l.state_dir.0, PathBuf::from("/var/lib/relocd"));
        assert_eq!(l.models_dir.1, Origin::DefaultPrefix);
    }
}
