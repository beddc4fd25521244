//! Process-level tests of the `cusgail` binary: data generation, its
//! determinism, the official Python MCAP readers, and clear errors on bad input.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn cusgail(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_cusgail")).args(args).output().expect("the cusgail binary runs")
}

fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// Generates `minutes` of a scenario with a short warm-up; panics with the
/// command's stderr if it fails.
fn generate(dir: &Path, name: &str, scenario: &str, seed: u64, minutes: f64) -> PathBuf {
    let out = dir.join(name);
    let output = cusgail(&[
        "data",
        "generate",
        "--scenario",
        scenario,
        "--minutes",
        &minutes.to_string(),
        "--seed",
        &seed.to_string(),
        "--warmup-s",
        "30",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(output.status.success(), "generate failed: {}", stderr(&output));
    out
}

fn info_json(file: &Path) -> serde_json::Value {
    let output = cusgail(&["data", "info", "--json", file.to_str().unwrap()]);
    assert!(output.status.success(), "info failed: {}", stderr(&output));
    serde_json::from_slice(&output.stdout).expect("info --json prints JSON")
}

#[test]
fn same_seed_gives_identical_bytes_and_another_seed_differs() {
    let dir = tempfile::tempdir().unwrap();
    let a = std::fs::read(generate(dir.path(), "a.mcap", "merge", 11, 1.0)).unwrap();
    let b = std::fs::read(generate(dir.path(), "b.mcap", "merge", 11, 1.0)).unwrap();
    let c = std::fs::read(generate(dir.path(), "c.mcap", "merge", 12, 1.0)).unwrap();
    assert!(a == b, "same seed, different bytes ({} vs {} bytes)", a.len(), b.len());
    assert!(a != c, "different seeds gave the same bytes");
}

#[test]
fn info_describes_a_generated_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = generate(dir.path(), "offramp.mcap", "offramp", 3, 2.0);
    let info = info_json(&file);
    assert_eq!(info["scenario"], "offramp");
    assert_eq!(info["frames"], 1200);
    assert!((info["minutes"].as_f64().unwrap() - 2.0).abs() < 1e-6);
    let vehicles = info["vehicles"].as_u64().unwrap();
    assert!(vehicles > 50, "two minutes of traffic: {vehicles} vehicles");
    let styles: u64 = info["styles"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(styles, vehicles);
    let speed = &info["speed"];
    assert!(speed["mean"].as_f64().unwrap() > 5.0 && speed["p95"].as_f64().unwrap() < 40.0, "{speed}");
    assert!(info["time_headway"]["count"].as_u64().unwrap() > 1000);
    assert!(info["departures"]["took_exit"].as_u64().unwrap() > 0, "the off-ramp is used");
    let table = cusgail(&["data", "info", file.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&table.stdout).contains("time headway (s)"));
}

/// The official readers from PyPI (`mcap`, `mcap-protobuf-support`,
/// `foxglove-schemas-protobuf`) decode what we write. They come with the
/// project's Python environment (`scripts/setup.sh`).
#[test]
fn official_python_readers_decode_the_file() {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let python = std::env::var_os("CUSGAIL_PYTHON").map(PathBuf::from).unwrap_or_else(|| repo.join(".venv/bin/python"));
    assert!(
        python.exists(),
        "{} is missing: run scripts/setup.sh (it installs python/requirements.txt)",
        python.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let file = generate(dir.path(), "m.mcap", "merge", 2, 0.5);
    let classified = cusgail(&["data", "classify", file.to_str().unwrap()]);
    assert!(classified.status.success(), "classify failed: {}", stderr(&classified));
    let output = Command::new(&python).arg(repo.join("python/check_dataset.py")).arg(&file).output().unwrap();
    assert!(output.status.success(), "python reader failed: {}", stderr(&output));
    let read: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let info = info_json(&file);
    assert_eq!(read["topics"]["/cusgail/frames"], 300);
    assert_eq!(read["topics"]["/cusgail/styles"], 1, "the driver classifier's labels decode too");
    assert_eq!(read["topics"]["/cusgail/vehicles"], info["vehicles"]);
    assert_eq!(read["vehicle_frames"], info["vehicle_frames"]);
    assert_eq!(read["scene_cubes"], info["vehicle_frames"], "one box per vehicle per frame");
    assert!(read["scene_lines"].as_u64().unwrap() > 5, "the road is drawn");
    assert_eq!(read["info"]["features"].as_u64().unwrap() as usize, cusgail_sim::observation::OBSERVATION_LEN);
}

/// `cusgail data classify` fits the driver classifier on training data and
/// labels other data with it; `cusgail data styles` scores it against the
/// simulator's ground truth.
#[test]
fn classify_labels_data_sets_and_styles_scores_them() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", 5, 2.0);
    let test = generate(dir.path(), "test.mcap", "offramp", 6, 1.0);
    let (train_path, test_path) = (train.to_str().unwrap(), test.to_str().unwrap());
    let vehicles = info_json(&train)["vehicles"].as_u64().unwrap();
    assert_clean_failure(&cusgail(&["data", "styles", train_path]), "run `cusgail data classify");
    assert_clean_failure(
        &cusgail(&["data", "classify", test_path, "--model-from", train_path]),
        "no driver classifier to label with",
    );
    assert_clean_failure(&cusgail(&["data", "classify", train_path, "--features", "shoe_size"]), "shoe_size");
    assert_clean_failure(&cusgail(&["data", "classify", train_path, "--window-s", "0"]), "--window-s");

    let fitted = cusgail(&["data", "classify", train_path]);
    assert!(fitted.status.success(), "classify failed: {}", stderr(&fitted));
    assert!(String::from_utf8_lossy(&fitted.stdout).contains("accuracy"));
    let styles = |file: &str| -> serde_json::Value {
        let output = cusgail(&["data", "styles", "--json", file]);
        assert!(output.status.success(), "styles failed: {}", stderr(&output));
        serde_json::from_slice(&output.stdout).unwrap()
    };
    let report = styles(train_path);
    let confusion: u64 = report["confusion"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap())
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(confusion, vehicles, "every vehicle is labelled and scored");
    let accuracy = report["accuracy"].as_f64().unwrap();
    assert!(accuracy > 0.85, "k-means on calibrated IDM parameters recovers the styles: {report}");
    assert!(report["moments"].as_u64().unwrap() > vehicles, "moments of 20 s, 1 s apart");
    let too_short = cusgail(&["data", "classify", train_path, "--window-s", "2"]);
    assert_clean_failure(&too_short, "a calibrated feature needs moments of at least 4 s");
    let whole = cusgail(&["data", "classify", train_path, "--window-s", "600"]);
    assert!(whole.status.success(), "classify --window-s 600 failed: {}", stderr(&whole));
    assert_eq!(styles(train_path)["moments"].as_u64().unwrap(), vehicles, "a moment longer than any track");
    assert!(cusgail(&["data", "classify", train_path]).status.success());

    let labelled = cusgail(&["data", "classify", test_path, "--model-from", train_path]);
    assert!(labelled.status.success(), "classify --model-from failed: {}", stderr(&labelled));
    let on_test = styles(test_path);
    assert_eq!(on_test["fitted_on"], report["fitted_on"], "the test data carries the training data's classifier");
    assert!(on_test["fitted_on"].as_str().unwrap().starts_with("merge seed 5"));
    // The data themselves are intact.
    assert_eq!(info_json(&test)["frames"], 600);
}

fn assert_clean_failure(output: &Output, expected: &str) {
    let err = stderr(output);
    assert!(!output.status.success(), "should fail, stderr: {err}");
    assert!(!err.contains("panicked"), "panicked instead of a clear error: {err}");
    assert!(err.contains(expected), "stderr should mention {expected:?}: {err}");
}

#[test]
fn bad_arguments_and_scenarios_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("x.mcap");
    let out = out.to_str().unwrap();
    assert_clean_failure(
        &cusgail(&["data", "generate", "--minutes", "0", "--out", out]),
        "--minutes must be more than 0",
    );
    assert_clean_failure(
        &cusgail(&["data", "generate", "--minutes=-1", "--out", out]),
        "--minutes must be more than 0",
    );
    assert_clean_failure(&cusgail(&["data", "generate", "--minutes", "ten", "--out", out]), "invalid value 'ten'");
    assert_clean_failure(
        &cusgail(&["data", "generate", "--scenario", "nowhere", "--out", out]),
        "built-in scenarios are: merge, interchange, offramp, arterial",
    );
    let bad = dir.path().join("bad.toml");
    let text = cusgail_sim::scenario::BUILTIN[0].1.replace("flow = 1400.0", "flow = 99999.0");
    std::fs::write(&bad, text).unwrap();
    assert_clean_failure(
        &cusgail(&["data", "generate", "--scenario", bad.to_str().unwrap(), "--out", out]),
        "entries[0].flow",
    );
    std::fs::write(&bad, "name = \"x\"\nspeed_limit = \"fast\"\n").unwrap();
    assert_clean_failure(
        &cusgail(&["data", "generate", "--scenario", bad.to_str().unwrap(), "--out", out]),
        "speed_limit",
    );
    let missing_dir = dir.path().join("no/such/dir/x.mcap");
    assert_clean_failure(
        &cusgail(&["data", "generate", "--minutes", "0.1", "--out", missing_dir.to_str().unwrap()]),
        "no/such/dir does not exist",
    );
    // A directory as --out is refused before an hour's data is generated
    // for it, and leaves nothing behind.
    let started = std::time::Instant::now();
    assert_clean_failure(
        &cusgail(&["data", "generate", "--minutes", "60", "--out", dir.path().to_str().unwrap()]),
        "is a directory; name a file",
    );
    assert!(started.elapsed().as_secs() < 20, "refused only after generating");
    // A road too long to build is refused naming the key, not an abort.
    std::fs::write(&bad, cusgail_sim::scenario::BUILTIN[0].1.replacen("length = ", "length = 1e12 #", 1)).unwrap();
    assert_clean_failure(
        &cusgail(&["data", "generate", "--scenario", bad.to_str().unwrap(), "--out", out]),
        "reference: the pieces add up to",
    );
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers, ["bad.toml"], "no temporary files left");
    assert_clean_failure(&cusgail(&["data", "frobnicate"]), "unrecognized subcommand");
}

#[test]
fn unreadable_truncated_or_foreign_files_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    assert_clean_failure(&cusgail(&["data", "info", "/nonexistent/file.mcap"]), "cannot read");
    let garbage = dir.path().join("garbage.mcap");
    std::fs::write(&garbage, b"this is not an mcap file at all").unwrap();
    assert_clean_failure(&cusgail(&["data", "info", garbage.to_str().unwrap()]), "not a readable MCAP data set");
    let good = std::fs::read(generate(dir.path(), "good.mcap", "merge", 1, 0.5)).unwrap();
    let truncated = dir.path().join("truncated.mcap");
    std::fs::write(&truncated, &good[..good.len() / 2]).unwrap();
    assert_clean_failure(&cusgail(&["data", "info", truncated.to_str().unwrap()]), "truncated.mcap");
}

#[test]
fn a_failed_generation_leaves_an_existing_file_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let file = generate(dir.path(), "keep.mcap", "merge", 1, 0.2);
    let before = std::fs::read(&file).unwrap();
    let output = cusgail(&["data", "generate", "--scenario", "nowhere", "--out", file.to_str().unwrap()]);
    assert!(!output.status.success());
    assert_eq!(std::fs::read(&file).unwrap(), before);
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers.len(), 1, "no temporary files left: {leftovers:?}");
}

/// `cusgail data synthesize`: the report covers every rare class (an empty
/// one too), the output serves replay but not episodes, and bad settings or
/// writing over the input are refused with nothing stored lost.
#[test]
fn synthesize_reports_every_rare_class_and_refuses_bad_settings() {
    let dir = tempfile::tempdir().unwrap();
    let train = generate(dir.path(), "train.mcap", "merge", 3, 2.0);
    let out = dir.path().join("dsd.mcap");
    let (train_path, out_path) = (train.to_str().unwrap(), out.to_str().unwrap());
    let output = cusgail(&["data", "synthesize", train_path, "--out", out_path, "--json"]);
    assert!(output.status.success(), "synthesize failed: {}", stderr(&output));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let classes = report["classes"].as_array().unwrap();
    let row = |name: &str| classes.iter().find(|c| c["class"] == name).unwrap_or_else(|| panic!("{name}: {report}"));
    // The merge road has no signal: an empty class is a row of zeros.
    let red = row("running_red_light");
    assert_eq!((red["real_events"].as_u64(), red["generated_events"].as_u64()), (Some(0), Some(0)));
    let lane_changes = row("continuous_lane_change");
    assert!(lane_changes["generated_events"].as_u64().unwrap() > 0, "{report}");
    // Synthesized lane changes look like lane changes, not like traffic at large.
    let (own, rest) = (&lane_changes["synthesized_to_class"]["speed"], &lane_changes["class_to_rest"]["speed"]);
    assert!(own.as_f64().unwrap() < rest.as_f64().unwrap(), "{report}");
    assert!(info_json(&out)["vehicles"].as_u64().unwrap() > 0);

    let settings = dir.path().join("dsd.toml");
    std::fs::write(&settings, "heading_perturbation = 2.0\n").unwrap();
    let refused =
        cusgail(&["data", "synthesize", train_path, "--out", out_path, "--config", settings.to_str().unwrap()]);
    assert_clean_failure(&refused, "dsd.heading_perturbation must be in [0, 0.3]");
    let before = std::fs::read(&train).unwrap();
    assert_clean_failure(&cusgail(&["data", "synthesize", train_path, "--out", train_path]), "is the input data set");
    assert_clean_failure(&cusgail(&["data", "synthesize", out_path, "--out", train_path]), "itself a synthesized");
    assert_eq!(std::fs::read(&train).unwrap(), before, "the input is untouched");
}

/// The collision-avoidance settings' errors name the flag that set them.
#[test]
fn avoidance_flags_are_refused_by_their_name_and_weights_bring_their_mechanism() {
    use cusgail_proto::prost::Message;
    let dir = tempfile::tempdir().unwrap();
    let data = generate(dir.path(), "d.mcap", "merge", 3, 0.2);
    let weights = dir.path().join("w.pb");
    std::fs::write(&weights, cusgail_policy::testing::random_weights(1, 0.01, 7).encode_to_vec()).unwrap();
    let output = Command::new(common::binary("cusgail-actor"))
        .args(["evaluate", "--weights"])
        .arg(&weights)
        .arg("--data")
        .arg(&data)
        .arg("--avoidance-expert")
        .arg(&weights)
        .arg("--avoidance-library")
        .arg(&data)
        .args(["--avoidance-neighbours", "0"])
        .output()
        .unwrap();
    assert_clean_failure(&output, "--avoidance-neighbours = 0: must be in 1..=");
    let evaluate = |flags: &[&str]| {
        Command::new(common::binary("cusgail-actor"))
            .args(["evaluate", "--weights"])
            .arg(&weights)
            .arg("--data")
            .arg(&data)
            .args(flags)
            .output()
            .unwrap()
    };
    // A setting with no mechanism to set (these weights carry none) is no silent no-op.
    let output = evaluate(&["--avoidance-threshold", "4"]);
    assert_clean_failure(&output, "--avoidance-threshold sets the mechanism of --avoidance-expert, which is not given");
    let output = evaluate(&["--no-avoidance", "--avoidance-keep-steering", "true"]);
    assert_clean_failure(&output, "--no-avoidance drives without the mechanism");
    // Weights that carry their experiment's mechanism need the library's data.
    let mut carrying = cusgail_policy::testing::random_weights(1, 0.01, 7);
    let settings = cusgail_policy::avoidance::AvoidanceConfig::default();
    carrying.collision_avoidance = Some(Box::new(settings.to_proto(carrying.clone())));
    std::fs::write(&weights, carrying.encode_to_vec()).unwrap();
    let output = evaluate(&[]);
    assert_clean_failure(&output, "give its training data with --avoidance-library");
    assert!(cusgail(&["data", "classify", data.to_str().unwrap()]).status.success(), "the policy drives by style");
    let output = evaluate(&["--avoidance-library", data.to_str().unwrap(), "--json"]);
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(report["rows"][0]["avoidance_trigger_rate"].is_number(), "it drives with the weights' mechanism: {report}");
    let output = evaluate(&["--no-avoidance", "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(report["rows"][0]["avoidance_trigger_rate"].is_null(), "--no-avoidance drives without: {report}");
}

/// Our own traffic out as SUMO FCD and in again through `cusgail data
/// import`: a data set every other command reads, with the classes as
/// ground truth for the classifier; bad input refused, nothing written.
#[test]
fn exported_fcd_imports_into_a_data_set_the_other_commands_read() {
    use cusgail_proto::prost::Message;
    let dir = tempfile::tempdir().unwrap();
    let recorded = generate(dir.path(), "merge.mcap", "merge", 4, 2.0);
    let (fcd, imported) = (dir.path().join("merge.fcd.xml"), dir.path().join("imported.mcap"));
    let path = |p: &Path| p.to_str().unwrap().to_string();
    let output = cusgail(&["data", "export", "--format", "sumo-fcd", &path(&recorded), "--out", &path(&fcd)]);
    assert!(output.status.success(), "export failed: {}", stderr(&output));
    let import = |extra: &[&str]| {
        let mut args = vec!["data", "import", "--format", "sumo-fcd"];
        args.extend_from_slice(extra);
        cusgail(&args)
    };
    let classes = "conservative=conservative,normal=normal,aggressive=aggressive";
    let output =
        import(&[&path(&fcd), "--road", "merge", "--class-styles", classes, "--json", "--out", &path(&imported)]);
    assert!(output.status.success(), "import failed: {}", stderr(&output));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).expect("--json prints the report");
    let kept_on_merge = report["vehicles"].as_u64().unwrap();
    assert!(kept_on_merge > 100, "{report}");

    let (original, again) = (info_json(&recorded), info_json(&imported));
    assert_eq!(again["scenario"], "merge");
    assert_eq!(again["frames"], original["frames"], "{again}");
    let output = cusgail(&["data", "classify", &path(&imported)]);
    assert!(output.status.success(), "classify failed: {}", stderr(&output));
    let output = cusgail(&["data", "styles", "--json", &path(&imported)]);
    assert!(output.status.success(), "styles failed: {}", stderr(&output));
    let styles: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(styles["accuracy"].as_f64().unwrap() > 0.5, "the classes scored the classifier: {styles}");
    // Episodes on imported data replay the vehicles the policy does not drive.
    let weights = dir.path().join("w.pb");
    std::fs::write(&weights, cusgail_policy::testing::random_weights(1, 0.01, 7).encode_to_vec()).unwrap();
    let output = Command::new(common::binary("cusgail-actor"))
        .args(["evaluate", "--weights", &path(&weights), "--data", &path(&imported), "--agents", "3"])
        .args(["--episodes", "2", "--json"])
        .output()
        .unwrap();
    assert!(output.status.success(), "evaluate failed: {}", stderr(&output));
    assert!(stderr(&output).contains("are replayed from the log (imported data)"), "{}", stderr(&output));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(report["rows"][0]["agents"], 3, "{report}");

    // Without --road, a road fitted to the lanes (written beside the
    // output, said on stderr) holds the traffic as the scenario's does.
    let fitted = dir.path().join("fitted.mcap");
    let output = import(&[&path(&fcd), "--json", "--out", &path(&fitted)]);
    assert!(output.status.success(), "import on a fitted road failed: {}", stderr(&output));
    assert!(stderr(&output).contains("fitted road written to"), "{}", stderr(&output));
    let on_fitted: serde_json::Value = serde_json::from_slice(&output.stdout).expect("stdout holds the report alone");
    let kept_on_fitted = on_fitted["vehicles"].as_u64().unwrap();
    assert!(kept_on_fitted as f64 >= 0.95 * kept_on_merge as f64, "{on_fitted}: {kept_on_merge} on merge");
    let road = std::fs::read_to_string(dir.path().join("fitted.road.toml")).unwrap();
    assert!(road.contains("[start]") && road.contains("road_2"), "{road}");

    // Bad input: a file without lanes and without its road, a broken file,
    // the input as output.
    let laneless = dir.path().join("laneless.xml");
    std::fs::write(&laneless, std::fs::read_to_string(&fcd).unwrap().replace(" lane=\"", " edge=\"")).unwrap();
    let refused = import(&[&path(&laneless), "--out", &path(&dir.path().join("no-road.mcap"))]);
    assert!(
        !refused.status.success() && stderr(&refused).contains("no <vehicle> has a lane attribute; give --road"),
        "{}",
        stderr(&refused)
    );
    let broken = dir.path().join("broken.xml");
    std::fs::write(
        &broken,
        "<fcd-export>\n<timestep time=\"0\">\n<vehicle id=\"1\" x=\"1\" y=\"oops\" angle=\"0\"/>\n",
    )
    .unwrap();
    let out = dir.path().join("broken.mcap");
    let refused = import(&[&path(&broken), "--road", "merge", "--out", &path(&out)]);
    assert!(
        stderr(&refused).contains("broken.xml: line 3") && stderr(&refused).contains("y=\"oops\""),
        "{}",
        stderr(&refused)
    );
    assert!(!out.exists(), "nothing is written for a bad input");
    let refused = import(&[&path(&fcd), "--road", "merge", "--out", &path(&fcd)]);
    assert!(stderr(&refused).contains("is one of the inputs"), "{}", stderr(&refused));
    assert!(std::fs::read_to_string(&fcd).unwrap().starts_with("<?xml"), "the input is untouched");
    let refused = import(&[&path(&fcd), "--road", "merge", "--direction", "lower", "--out", &path(&out)]);
    assert!(stderr(&refused).contains("--direction is for --format highd only"), "{}", stderr(&refused));
}
