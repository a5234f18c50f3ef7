//! The Debian package, built by `cargo deb` from the release binary and ./setup.sh's model,
//! unpacked into a temporary root (`dpkg-deb -x`, as `dpkg -i` would lay it out), and run from
//! its installed files alone: the checkout is hidden behind an empty tmpfs for every installed
//! command (a private mount namespace, `unshare -m`; root only, as in CI), so a path into it
//! compiled into the binary or looked up at run time fails the test.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use crate::common;

const CHECKOUT: &str = env!("CARGO_MANIFEST_DIR");

fn ok(out: Output, what: &str) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{what} failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// `cmd` run with the checkout hidden, when this user may make a mount namespace.
fn hidden_checkout(cmd: &mut Command) -> Command {
    let mut wrapped = Command::new("unshare");
    wrapped
        .args([
            "-m",
            "sh",
            "-c",
            r#"mount -t tmpfs tmpfs "$0" && exec "$@""#,
            CHECKOUT,
        ])
        .arg(cmd.get_program())
        .args(cmd.get_args());
    for (k, v) in cmd.get_envs() {
        match v {
            Some(v) => wrapped.env(k, v),
            None => wrapped.env_remove(k),
        };
    }
    if let Some(d) = cmd.get_current_dir() {
        wrapped.current_dir(d);
    }
    wrapped
}

fn can_hide_checkout() -> bool {
    Command::new("unshare")
        .args(["-m", "sh", "-c", "mount -t tmpfs tmpfs /mnt"])
        .status()
        .is_ok_and(|s| s.success())
}

/// The onnxruntime wheel's library, copied out of the checkout's .venv (the user's own ONNX
/// Runtime, as on a board).
fn copy_onnx_runtime(to: &Path) -> PathBuf {
    let capi = Path::new(CHECKOUT).join(".venv/lib/python3.11/site-packages/onnxruntime/capi");
    let lib = std::fs::read_dir(&capi)
        .unwrap_or_else(|e| panic!("{}: {e} (run ./setup.sh)", capi.display()))
        .flatten()
        .map(|e| e.path())
        .find(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("libonnxruntime.so.1."))
        })
        .expect("libonnxruntime.so.1.* in the wheel");
    std::fs::create_dir_all(to).unwrap();
    let dest = to.join("libonnxruntime.so");
    std::fs::copy(&lib, &dest).unwrap();
    dest
}

/// pymavlink and what it imports, copied out of the .venv, for the base interpreter: the
/// flight-controller stand-in of `relocd sitl` on a machine without the checkout.
fn copy_pymavlink(to: &Path) -> (PathBuf, PathBuf) {
    let venv = Path::new(CHECKOUT).join(".venv");
    let site = venv.join("lib/python3.11/site-packages");
    for pkg in ["pymavlink", "fastcrc", "lxml", "serial"] {
        let out = Command::new("cp")
            .arg("-r")
            .arg(site.join(pkg))
            .arg(to)
            .output()
            .unwrap();
        ok(out, &format!("copying {pkg}"));
    }
    let cfg = std::fs::read_to_string(venv.join("pyvenv.cfg")).unwrap();
    let python = cfg
        .lines()
        .find_map(|l| l.strip_prefix("executable = "))
        .expect("executable in pyvenv.cfg");
    (PathBuf::from(python.trim()), to.to_path_buf())
}

/// The first 24 s of the default mission: world 0 in the west, a kidnap, the revisit.
const SHORT_MISSION: &str = "name: installed_check
camera_rate_hz: 20
scene: {room_size_m: [8.0, 6.0, 3.0], seed: 1, boxes: 3, pillars: 2}
render: {seed: 1, noise_std_dn: 1.5, exposure_jitter: 0.05}
trajectory:
  waypoints:
    - {t_s: 0.0, position_m: [2.0, 3.0, 1.3], yaw_deg: 180}
    - {t_s: 4.0, position_m: [2.0, 1.8, 1.3], yaw_deg: 225}
    - {t_s: 8.0, position_m: [3.0, 1.5, 1.5], yaw_deg: 270}
    - {t_s: 12.0, position_m: [2.5, 4.2, 1.4], yaw_deg: 150}
    - {t_s: 16.0, position_m: [2.2, 2.8, 1.3], yaw_deg: 180}
    - {t_s: 20.0, position_m: [2.2, 2.0, 1.3], yaw_deg: 220}
    - {t_s: 24.0, position_m: [3.0, 1.6, 1.4], yaw_deg: 260}
kidnaps:
  - {start_s: 14.0, end_s: 16.0}
";

/// Runs the package's postinst as dpkg would (`configure`), in a private mount namespace whose
/// /etc is a copy and whose /var/lib is empty, so the machine's users are untouched. #37: the
/// state folder was left to systemd's `StateDirectory=`, so `relocd run` by hand as `relocd`
/// failed, and adduser warned that the home could not be accessed.
fn postinst_makes_the_state_folder(postinst: &Path, tmp: &Path) {
    let etc = tmp.join("etc-copy");
    let var_lib = tmp.join("var-lib");
    std::fs::create_dir_all(&var_lib).unwrap();
    ok(
        Command::new("cp")
            .arg("-a")
            .arg("/etc")
            .arg(&etc)
            .output()
            .unwrap(),
        "copying /etc",
    );
    let script = r#"set -e
mount --bind "$1" /etc
mount --bind "$2" /var/lib
sh "$3" configure
stat -c 'owner %U:%G mode %a' /var/lib/relocd
setpriv --reuid relocd --regid relocd --clear-groups sh -c 'echo x > /var/lib/relocd/probe && echo writable by relocd'
"#;
    let out = Command::new("unshare")
        .args(["-m", "sh", "-c", script, "sh"])
        .arg(&etc)
        .arg(&var_lib)
        .arg(postinst)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let stdout = ok(out, "the postinst, configure");
    assert!(stdout.contains("owner relocd:relocd mode 750"), "{stdout}");
    assert!(stdout.contains("writable by relocd"), "{stdout}");
    assert!(
        !stderr.to_lowercase().contains("warning"),
        "the postinst warned: {stderr}"
    );
}

#[test]
fn the_package_installs_and_runs_from_its_own_files_with_no_checkout() {
    // cargo-deb packages target/release/relocd: this test's own binary must be that one.
    assert!(
        Path::new(env!("CARGO_BIN_EXE_relocd")).ends_with("release/relocd"),
        "run the tests with --release (README), so that the packaged binary is the tested one"
    );
    // cargo-deb, dpkg-deb and a replay through the installed daemon: 63 s of CPU over 58 s.
    let _cpu = common::cpu(1.1);
    let tmp = tempfile::tempdir().unwrap();
    let deb = tmp.path().join("relocd.deb");
    let built = Command::new("cargo")
        .current_dir(CHECKOUT)
        .args(["deb", "--no-build", "--strip", "--output"])
        .arg(&deb)
        .output()
        .expect("cargo deb (./setup.sh installs cargo-deb)");
    ok(built, "cargo deb --no-build --strip");

    // What dpkg would check and run.
    let field = |f: &str| {
        let out = Command::new("dpkg-deb")
            .arg("-f")
            .arg(&deb)
            .arg(f)
            .output()
            .unwrap();
        ok(out, "dpkg-deb -f")
    };
    let depends = field("Depends");
    for lib in [
        "libopencv-core",
        "libopencv-features2d",
        "libopencv-calib3d",
        "adduser",
    ] {
        assert!(depends.contains(lib), "Depends lacks {lib}: {depends}");
    }
    let root = tmp.path().join("root");
    ok(
        Command::new("dpkg-deb")
            .arg("-x")
            .arg(&deb)
            .arg(&root)
            .output()
            .unwrap(),
        "dpkg-deb -x",
    );
    let control = tmp.path().join("control");
    ok(
        Command::new("dpkg-deb")
            .arg("-e")
            .arg(&deb)
            .arg(&control)
            .output()
            .unwrap(),
        "dpkg-deb -e",
    );
    let conffiles = std::fs::read_to_string(control.join("conffiles")).unwrap();
    assert!(conffiles.contains("/etc/relocd/relocd.yaml"), "{conffiles}");
    let postinst = std::fs::read_to_string(control.join("postinst")).unwrap();
    assert!(postinst.contains("adduser --system"), "{postinst}");
    let unit = std::fs::read_to_string(root.join("usr/lib/systemd/system/relocd.service")).unwrap();
    for line in [
        "Type=notify",
        "WatchdogSec=",
        "User=relocd",
        "Restart=on-failure",
        "StateDirectory=relocd",
        "ExecStart=/usr/bin/relocd run --params /etc/relocd/relocd.yaml",
    ] {
        assert!(
            unit.lines().any(|l| l.starts_with(line)),
            "unit lacks {line}"
        );
    }
    let bin = root.join("usr/bin/relocd");
    for f in [
        "usr/share/relocd/models/relocd_netvlad_512.onnx",
        "usr/share/relocd/textures/brick.png",
        "usr/share/relocd/sitl/fc_standin.py",
        "etc/relocd/relocd.yaml",
        "etc/default/relocd",
        "usr/share/doc/relocd/README.md",
    ] {
        assert!(root.join(f).is_file(), "{f} not in the package");
    }
    // Only pictures among the textures (#37: a stray _fetchers.py was shipped there); their
    // sources and licences are documentation.
    let strays: Vec<String> = std::fs::read_dir(root.join("usr/share/relocd/textures"))
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !(n.ends_with(".png") || n.ends_with(".jpg")))
        .collect();
    assert!(strays.is_empty(), "not textures: {strays:?}");
    assert!(
        root.join("usr/share/doc/relocd/texture-sources.py")
            .is_file()
    );
    if can_hide_checkout() {
        postinst_makes_the_state_folder(&control.join("postinst"), tmp.path());
    } else {
        eprintln!(
            "NOTICE: cannot make a mount namespace here (not root?): the postinst is not run; CI runs it"
        );
    }

    // The user's own ONNX Runtime and Python, outside the checkout.
    let ort = copy_onnx_runtime(&tmp.path().join("ort"));
    let pylib = tmp.path().join("pylib");
    std::fs::create_dir_all(&pylib).unwrap();
    let (python, pythonpath) = copy_pymavlink(&pylib);
    let home = tmp.path().join("home");
    std::fs::create_dir_all(&home).unwrap();
    let hide = can_hide_checkout();
    if !hide {
        eprintln!(
            "NOTICE: cannot make a mount namespace here (not root?): the installed commands run with the checkout in place; CI runs them with it hidden"
        );
    }
    let installed = |args: &[&str]| {
        let mut c = Command::new(&bin);
        c.args(args)
            .current_dir(tmp.path())
            .env_clear()
            .env("PATH", "/usr/bin:/bin")
            .env("HOME", &home)
            .env("ORT_DYLIB_PATH", &ort)
            .env("RELOCD_PYTHON", &python)
            .env("PYTHONPATH", &pythonpath);
        let out = if hide { hidden_checkout(&mut c) } else { c }
            .output()
            .unwrap();
        ok(out, &format!("installed relocd {}", args.join(" ")))
    };

    // With no file named: the installed /etc/relocd/relocd.yaml (under the unpacked root).
    let check = installed(&["params", "check"]);
    assert!(
        check.contains(&format!(
            "{}: ok",
            root.join("etc/relocd/relocd.yaml").display()
        )),
        "{check}"
    );
    let info = installed(&["model", "info", "--json"]);
    let info: serde_json::Value = serde_json::from_str(info.lines().last().unwrap()).unwrap();
    assert_eq!(info["descriptor_dim"], 512);
    assert_eq!(
        info["model"],
        root.join("usr/share/relocd/models/relocd_netvlad_512.onnx")
            .display()
            .to_string()
    );

    let mission = tmp.path().join("mission.yaml");
    std::fs::write(&mission, SHORT_MISSION).unwrap();
    let out = tmp.path().join("sitl");
    let report = installed(&[
        "sitl",
        mission.to_str().unwrap(),
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    let r: serde_json::Value = serde_json::from_str(report.lines().last().unwrap()).unwrap();
    assert_eq!(r["worlds_created"], 2, "{r}");
    assert_eq!(r["worlds_unmerged"], 0, "the kidnap was recovered: {r}");
    assert!(r["ate_output_m"].as_f64().unwrap() <= 0.10, "{r}");
    // The render cache went to the user's cache folder, not into a checkout.
    assert!(home.join(".cache/relocd").is_dir());
    // The daemon said where each file came from.
    let log = std::fs::read_to_string(out.join("daemon.log")).unwrap();
    for line in ["descriptor model", "ONNX Runtime library", "state folder"] {
        assert!(log.contains(line), "daemon.log lacks {line}");
    }
    assert!(
        !log.contains(CHECKOUT),
        "the installed daemon touched the checkout"
    );
}
