//! Parameters set from a ground station, kept apart from the user's parameters file.
//!
//! The user's file is theirs: comments, layout, mode and symlinks stay as they made them, and a
//! command-line override is never written anywhere. What a ground station sets over MAVLink
//! goes into an overrides file in the daemon's state folder, which is layered over the user's
//! file at the next start. Deleting the overrides file (or a key of it) returns to the user's
//! values.
//!
//! The file may hold only what the link may set (a parameter with a MAVLink id). relocd never
//! writes anything else there, so another key means the file was edited by hand or by someone
//! who should not have; the daemon refuses to start and names the key, rather than ignoring it
//! with a warning that nobody on a companion computer reads. A refused start fails before
//! take-off (the autopilot sees no vision and its pre-arm checks say so), while a silently
//! layered `mavlink.signing_key_file: ""` would fly with signing off.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{Entry, PARAMS, ParamInfo, ParamsError, Problem, Value, entries_from_yaml_str};
use crate::util::text_file;

/// Name of the overrides file inside the state folder.
pub const FILE_NAME: &str = "param_overrides.yaml";

/// The overrides file of a state folder.
pub fn file_in(state_dir: &Path) -> PathBuf {
    state_dir.join(FILE_NAME)
}

/// Ground-station values by parameter path.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Overrides {
    values: BTreeMap<&'static str, Value>,
}

impl Overrides {
    /// Reads an overrides file, validated like a parameters file (every problem is reported with
    /// its key), and refuses any key that the link may not set. No file means no overrides.
    /// Reading changes nothing (`params list` reads a running daemon's file); the daemon calls
    /// [`Overrides::remove_stale_temporaries`] first.
    pub fn load(path: &Path) -> Result<Overrides, ParamsError> {
        let file = path.display().to_string();
        let text = match text_file::read_text(path, text_file::CONFIG_MAX_BYTES) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Overrides::default()),
            Err(source) => return Err(ParamsError::Read { file, source }),
        };
        let mut o = Overrides::default();
        let mut problems = Vec::new();
        for e in entries_from_yaml_str(&text, &file)? {
            if e.info.mav_id.is_none() {
                problems.push(Problem {
                    path: e.info.path.to_string(),
                    message: "no ground station may set this key, so relocd never writes it \
                              here; set it in the parameters file and remove it from this one"
                        .to_string(),
                });
                continue;
            }
            o.values.insert(e.info.path, e.value);
        }
        if !problems.is_empty() {
            return Err(ParamsError::Invalid { file, problems });
        }
        Ok(o)
    }

    /// Removes the temporaries a writer killed mid-write left beside `path`; only the daemon
    /// that is about to own the file may do this (a running one may be writing one now).
    pub fn remove_stale_temporaries(path: &Path) {
        let removed = text_file::remove_stale_temporaries(path);
        if removed > 0 {
            tracing::info!(file = %path.display(), removed, "removed temporaries of an interrupted overrides write");
        }
    }

    /// Records a value a ground station set (already validated by [`super::Params::set`]).
    pub fn record(&mut self, info: &'static ParamInfo, value: Value) {
        self.values.insert(info.path, value);
    }

    pub fn contains(&self, path: &str) -> bool {
        self.values.contains_key(path)
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// The overrides as entries, in parameter-table order, for [`super::Params::apply`].
    pub fn entries(&self) -> Vec<Entry> {
        PARAMS
            .iter()
            .filter_map(|info| {
                self.values.get(info.path).map(|v| Entry {
                    info,
                    value: v.clone(),
                })
            })
            .collect()
    }

    /// The file text: one section per group of overridden keys, each with its unit and range.
    pub fn to_yaml(&self) -> String {
        let mut out = String::from(
            "# relocd: parameters set from a ground station, layered over the parameters file at\n\
             # start. relocd writes this file; delete a key (or the file) to return to the\n\
             # parameters file's value.\n",
        );
        let mut section = "";
        for e in self.entries() {
            let (s, key) = e.info.path.split_once('.').unwrap_or(("", e.info.path));
            if s != section {
                out.push_str(&format!("{s}:\n"));
                section = s;
            }
            let unit = if e.info.unit.is_empty() {
                String::new()
            } else {
                format!("unit: {}; ", e.info.unit)
            };
            out.push_str(&format!(
                "  {key}: {}  # {unit}range: {}\n",
                super::value_to_yaml_text(&e.value),
                e.info.kind.range_text()
            ));
        }
        out
    }

    /// Writes the file atomically (see [`text_file::write_atomic`]); a new file is 0600.
    pub fn save(&self, path: &Path) -> Result<(), ParamsError> {
        text_file::write_atomic(path, self.to_yaml().as_bytes(), 0o600).map_err(|source| {
            ParamsError::Write {
                file: path.display().to_string(),
                source,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;

    #[test]
    fn overrides_round_trip_and_layer_over_the_users_values() {
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = file_in(dir.path());
        assert!(Overrides::load(&path).expect("no file").is_empty());
        let mut params =
            Params::from_yaml_str("vio:\n  kidnap_min_feat: 30\n", "user").expect("user file");
        let mut o = Overrides::default();
        let info = crate::params::by_mav_id("PR_THRESHOLD").expect("PR_THRESHOLD");
        o.record(info, Value::Real(0.65));
        o.save(&path).expect("save");
        let back = Overrides::load(&path).expect("load");
        assert_eq!(back, o);
        params.apply(&back.entries(), "overrides").expect("apply");
        assert_eq!(params.place_recognition.threshold, 0.65);
        assert_eq!(params.vio.kidnap_min_feat, 30, "the user's value stays");
        // A hand-edited overrides file is validated like a parameters file.
        std::fs::write(&path, "place_recognition:\n  threshold: 7\n").expect("edit");
        let e = Overrides::load(&path).expect_err("out of range");
        assert!(e.to_string().contains("place_recognition.threshold"), "{e}");
    }

    #[test]
    fn keys_the_link_cannot_set_are_refused_by_name() {
        // What an attacker with the state folder wrote (#37): signing off, more ground stations,
        // MAVLink 1 on. Every key is named; none is layered.
        let dir = tempfile::tempdir().expect("temporary folder");
        let path = file_in(dir.path());
        std::fs::write(
            &path,
            "mavlink:\n  signing_key_file: \"\"\n  gcs_system_ids: \"1,2,3,42,99\"\n  \
             accept_mavlink1: true\nplace_recognition:\n  threshold: 0.6\n",
        )
        .expect("write");
        let e = Overrides::load(&path).expect_err("foreign keys");
        let text = e.to_string();
        for key in [
            "mavlink.signing_key_file",
            "mavlink.gcs_system_ids",
            "mavlink.accept_mavlink1",
        ] {
            assert!(text.contains(key), "{key} not named: {text}");
        }
        assert!(!text.contains("place_recognition.threshold"), "{text}");
    }
}
