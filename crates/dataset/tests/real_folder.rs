//! Folders of images as unlabeled domains: one manifest per domain folder, conditions from the
//! folder names, nested images found, bad trees refused with the path named.
use md4all_dataset::real::folder_domains::read;
use md4all_dataset::Condition;
use std::path::Path;

fn image(path: &Path, w: u32, h: u32) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7])).save(path).unwrap();
}

#[test]
fn domain_folders_become_manifests() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("domains");
    image(&root.join("day/a.png"), 8, 4);
    image(&root.join("day/seq1/b.jpg"), 8, 4);
    image(&root.join("night/c.png"), 6, 3);
    image(&root.join("night_rain/x/y/d.png"), 5, 5);
    std::fs::write(root.join("day/notes.txt"), b"not an image").unwrap();
    let out = dir.path().join("manifests");
    let (m, r) = read(&root, &out).unwrap();
    assert_eq!(r.domains.len(), 3);
    assert_eq!((r.domains["day"], r.domains["night"], r.domains["night_rain"]), (2, 1, 1));
    assert_eq!(m["day"].samples[1].image, "../domains/day/seq1/b.jpg");
    assert_eq!(m["night_rain"].samples[0].condition, Condition::NightRain);
    assert!(m["day"].samples.iter().all(|s| s.condition == Condition::DayClear && s.depth.is_none()));
    assert_eq!((m["night"].samples[0].width, m["night"].samples[0].height), (6, 3));
    for name in ["day", "night", "night_rain"] {
        let report = md4all_dataset::check::check(&out.join(format!("{name}.jsonl"))).unwrap();
        assert!(report.is_ok(), "{name}: {:?}", report.problems);
    }

    image(&root.join("dusk/e.png"), 4, 4);
    let e = format!("{:#}", read(&root, &out).unwrap_err());
    assert!(e.contains("dusk") && e.contains("no condition"), "{e}");
    std::fs::remove_dir_all(root.join("dusk")).unwrap();
    std::fs::create_dir_all(root.join("fog")).unwrap();
    let e = format!("{:#}", read(&root, &out).unwrap_err());
    assert!(e.contains("fog") && e.contains("holds no images"), "{e}");
    std::fs::remove_dir_all(root.join("fog")).unwrap();
    std::fs::write(root.join("night/broken.png"), b"\x89PNG\r\n").unwrap();
    let e = format!("{:#}", read(&root, &out).unwrap_err());
    assert!(e.contains("broken.png") && e.contains("cannot be read"), "{e}");
}
