//! Reading `rth-dataset/1` directories. The fixture was written by
//! `rth-collect --episodes 1 --max-steps 3 --chunk-episodes 1` with two tasks;
//! pytest also writes a fresh dataset and checks it with `rth-models dataset`.

use std::path::{Path, PathBuf};

use rth_models::{Dataset, LanguageMotion};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dataset-tiny")
}

fn copy_fixture() -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    for sub in ["meta", "data"] {
        std::fs::create_dir(dir.path().join(sub)).unwrap();
        for entry in std::fs::read_dir(fixture().join(sub)).unwrap() {
            let entry = entry.unwrap();
            std::fs::copy(entry.path(), dir.path().join(sub).join(entry.file_name())).unwrap();
        }
    }
    dir
}

fn open_and_validate_error(dir: &Path) -> String {
    match Dataset::open(dir).and_then(|d| d.validate()) {
        Ok(_) => panic!("{} validated but should not", dir.display()),
        Err(e) => e.to_string(),
    }
}

fn edit(path: &Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(from), "{from:?} not in {}", path.display());
    std::fs::write(path, text.replacen(from, to, 1)).unwrap();
}

#[test]
fn the_fixture_reads_back_with_every_column() {
    let dataset = Dataset::open(fixture()).unwrap();
    assert_eq!(dataset.info.action_names.len(), 8);
    assert_eq!(dataset.info.chunks.len(), 2);
    let summary = dataset.validate().unwrap();
    assert_eq!((summary.episodes, summary.frames), (2, 6));
    assert_eq!(summary.tasks["pick the red cube"].frames, 3);
    assert_eq!(summary.tasks["push the red cube left"].episodes, 1);

    let steps: Vec<_> = dataset.steps().collect::<Result<_, _>>().unwrap();
    assert_eq!(steps.len(), 6);
    let first = &steps[0];
    assert_eq!((first.episode_index, first.frame_index), (0, 0));
    assert_eq!(
        first.state,
        vec![0.0, 0.0, 0.25, 0.0, -1.0],
        "starts at home, open"
    );
    assert!(!first.done && steps[2].done && steps[5].done);
    let img = first.decode_image().unwrap();
    assert_eq!((img.width(), img.height()), (96, 96));
    for step in &steps {
        assert_eq!(step.action.len(), 8);
        LanguageMotion::parse(&step.motion).unwrap();
    }
}

#[test]
fn object_positions_read_back_where_the_collector_recorded_them() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dataset-objects-tiny");
    let dataset = Dataset::open(&dir).unwrap();
    let names = &dataset.info.object_position_names;
    assert_eq!(names.len(), 12);
    assert_eq!(
        (names[0].as_str(), names[11].as_str()),
        ("red_cube_x", "blue_cylinder_z")
    );
    dataset.validate().unwrap();
    for step in dataset.steps() {
        let objects = step.unwrap().objects;
        assert_eq!(objects.len(), 12);
        // Every object starts on the table, within the reset's ±0.12 m square.
        for xyz in objects.chunks(3) {
            assert!(xyz[0].abs() <= 0.13 && xyz[1].abs() <= 0.13, "{objects:?}");
            assert!((0.0..0.06).contains(&xyz[2]), "{objects:?}");
        }
    }
    // A dataset that records none leaves the field empty.
    let old = Dataset::open(fixture()).unwrap();
    assert!(old.info.object_position_names.is_empty());
    assert!(old.steps().all(|s| s.unwrap().objects.is_empty()));
}

#[test]
fn object_position_names_without_the_column_are_an_error() {
    let dir = copy_fixture();
    edit(
        &dir.path().join("meta/info.json"),
        "\"tasks\"",
        "\"object_position_names\": [\"red_cube_x\"],\n  \"tasks\"",
    );
    let err = open_and_validate_error(dir.path());
    assert!(err.contains("missing column objects"), "{err}");
}

#[test]
fn motions_in_the_fixture_are_the_rust_labelers() {
    let policy = rth_models::load_policy_dir(
        Path::new(rth_models::DEFAULT_CHECKPOINT_DIR),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    for step in Dataset::open(fixture()).unwrap().steps() {
        let step = step.unwrap();
        assert_eq!(
            policy.labeler.label(&step.action).unwrap().to_string(),
            step.motion
        );
    }
}

#[test]
fn an_interrupted_collection_is_named() {
    let dir = copy_fixture();
    std::fs::remove_file(dir.path().join("meta/info.json")).unwrap();
    assert!(open_and_validate_error(dir.path()).contains("interrupted"));
}

#[test]
fn metadata_that_disagrees_with_the_data_is_rejected() {
    let dir = copy_fixture();
    edit(
        &dir.path().join("meta/episodes.jsonl"),
        "\"length\": 3",
        "\"length\": 4",
    );
    let err = open_and_validate_error(dir.path());
    assert!(err.contains("length 4"), "{err}");

    let dir = copy_fixture();
    edit(
        &dir.path().join("meta/info.json"),
        "\"total_episodes\": 2",
        "\"total_episodes\": 3",
    );
    assert!(open_and_validate_error(dir.path()).contains("total_episodes = 3"));

    let dir = copy_fixture();
    edit(
        &dir.path().join("meta/info.json"),
        "rth-dataset/1",
        "rth-dataset/9",
    );
    assert!(open_and_validate_error(dir.path()).contains("format"));

    let dir = copy_fixture();
    edit(
        &dir.path().join("meta/info.json"),
        "data/chunk-001.parquet",
        "../chunk-001.parquet",
    );
    assert!(open_and_validate_error(dir.path()).contains("outside the dataset"));
}

#[test]
fn a_truncated_or_foreign_parquet_file_is_an_error_not_a_panic() {
    let dir = copy_fixture();
    let chunk = dir.path().join("data/chunk-001.parquet");
    let bytes = std::fs::read(&chunk).unwrap();
    std::fs::write(&chunk, &bytes[..bytes.len() / 2]).unwrap();
    assert!(open_and_validate_error(dir.path()).contains("chunk-001.parquet"));

    let dir = copy_fixture();
    let action_space_mismatch = dir.path().join("meta/info.json");
    edit(&action_space_mismatch, "\"hand_x\",", "");
    let err = open_and_validate_error(dir.path());
    assert!(
        err.contains("column state: expected 4 finite values"),
        "{err}"
    );
}

#[test]
fn a_missing_folder_is_named_as_missing() {
    let dir = tempfile::tempdir().unwrap();
    let err = open_and_validate_error(&dir.path().join("no-such-dataset"));
    assert!(err.contains("no such directory"), "{err}");
}

/// The `rth-models` command line on datasets and `init`.
#[test]
fn the_cli_prints_a_verdict_and_names_new_checkpoints_after_preset_and_seed() {
    let bin = env!("CARGO_BIN_EXE_rth-models");
    let out = std::process::Command::new(bin)
        .arg("dataset")
        .arg(fixture())
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("valid: 2 episodes (0 successful)"),
        "{stderr}"
    );

    let dir = tempfile::tempdir().unwrap();
    for (seed, name) in [
        ("0", "rth-tiny-untrained"),
        ("3", "rth-tiny-untrained-seed3"),
    ] {
        let ckpt = dir.path().join(seed);
        let out = std::process::Command::new(bin)
            .args(["init", "--preset", "tiny", "--seed", seed, "--out"])
            .arg(&ckpt)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let config = std::fs::read_to_string(ckpt.join("config.json")).unwrap();
        assert!(
            config.contains(&format!("\"name\": \"{name}\"")),
            "{config}"
        );
    }
}

/// `rth-models … | head`: a reader that goes away ends the CLI quietly.
#[cfg(unix)]
#[test]
fn a_closed_stdout_ends_the_cli_quietly_not_with_a_panic() {
    use std::os::unix::process::ExitStatusExt;
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_rth-models"))
        .args(["parse", "move arm up"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Almost always gone before the CLI prints; if it printed first, it exited 0.
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(
        out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
        "{:?}",
        out.status
    );
}

#[test]
fn training_keeps_failed_episodes_only_of_a_dataset_that_says_so() {
    use rth_models::config::MotionTarget;
    use rth_models::training::examples::Examples;

    let policy = rth_models::load_policy_dir(
        Path::new(rth_models::DEFAULT_CHECKPOINT_DIR),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    let load = |dir: &Path| {
        Examples::load(
            &[dir.to_path_buf()],
            &policy,
            false,
            0,
            MotionTarget::Next,
            |_| {},
        )
    };
    let dir = copy_fixture();
    let err = load(dir.path())
        .err()
        .expect("both fixture episodes failed");
    assert!(
        err.to_string().contains("no steps of successful episodes"),
        "{err}"
    );

    edit(
        &dir.path().join("meta/info.json"),
        "\"chunks\"",
        "\"keep_failed_episodes\": true,\n  \"chunks\"",
    );
    let examples = load(dir.path()).unwrap();
    assert_eq!((examples.episodes.len(), examples.all.len()), (2, 6));
}
