//! `.npy` files: numpy reads what we write, and we refuse what we cannot represent.

use std::path::PathBuf;
use std::process::Command;

use model::motion::npy::{self, Array};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("duet-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs Python with numpy; fails (does not skip) when numpy is not importable.
fn python(code: &str) -> String {
    let out = Command::new("python3").args(["-c", code]).output();
    let out = match out {
        Ok(o) => o,
        Err(e) => panic!("cannot run python3 ({e}); run scripts/setup.sh, which installs numpy for the python3 on PATH"),
    };
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !err.contains("No module named 'numpy'"),
        "numpy is not importable by python3: run scripts/setup.sh (python3 -m pip install numpy)"
    );
    assert!(out.status.success(), "python failed: {err}");
    String::from_utf8_lossy(&out.stdout).trim().to_string()
}

#[test]
fn numpy_reads_our_files() {
    let dir = temp_dir("npy");
    let shapes: [Vec<usize>; 3] = [vec![2, 5, 263], vec![2, 4], vec![2, 6, 22, 3]];
    for (k, shape) in shapes.iter().enumerate() {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = (0..n).map(|i| i as f32 * 0.5 - 3.25).collect();
        let path = dir.join(format!("a{k}.npy"));
        npy::write(&path, &Array::new(shape.clone(), data).unwrap()).unwrap();
        let got = python(&format!(
            "import numpy as np; a = np.load('{}'); assert a.dtype == np.float32 and a.flags['C_CONTIGUOUS']; \
             r = np.arange(a.size, dtype=np.float32).reshape(a.shape) * 0.5 - 3.25; assert (a == r).all(); print(a.shape)",
            path.display()
        ));
        let want = format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", "));
        assert_eq!(got, want);
        // The header keeps the data 64-byte aligned, as numpy's own writer does.
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!((bytes.len() - 4 * n) % 64, 0);
        assert_eq!(npy::read(&path).unwrap().shape, *shape);
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn numpy_files_are_read_and_wrong_ones_refused() {
    let dir = temp_dir("npy-in");
    let p = |n: &str| dir.join(n).display().to_string();
    python(&format!(
        "import numpy as np\n\
         a = np.arange(24, dtype='<f4').reshape(2, 3, 4)\n\
         np.save('{}', a)\n\
         np.save('{}', a.astype(np.float64))\n\
         np.save('{}', np.asfortranarray(a))\n\
         np.save('{}', a.astype('>f4'))\n",
        p("ok.npy"),
        p("f8.npy"),
        p("fortran.npy"),
        p("big.npy")
    ));
    let ok = npy::read(&dir.join("ok.npy")).unwrap();
    assert_eq!(ok.shape, vec![2, 3, 4]);
    assert_eq!(ok.data, (0..24).map(|i| i as f32).collect::<Vec<_>>());
    let e = npy::read(&dir.join("f8.npy")).unwrap_err().to_string();
    assert!(e.contains("f8.npy") && e.contains("<f8") && e.contains("<f4"), "{e}");
    let e = npy::read(&dir.join("fortran.npy")).unwrap_err().to_string();
    assert!(e.contains("Fortran"), "{e}");
    let e = npy::read(&dir.join("big.npy")).unwrap_err().to_string();
    assert!(e.contains(">f4"), "{e}");
    let e = npy::read_shaped(&dir.join("ok.npy"), &[Some(2), None, Some(263)]).unwrap_err().to_string();
    assert!(e.contains("ok.npy") && e.contains("[2, N, 263]"), "{e}");
    assert!(npy::read_shaped(&dir.join("ok.npy"), &[Some(2), None, Some(4)]).is_ok());
    let e = npy::from_bytes(b"not numpy at all", "x.npy").unwrap_err().to_string();
    assert!(e.contains("x.npy") && e.contains("magic"), "{e}");
    let mut cut = std::fs::read(dir.join("ok.npy")).unwrap();
    cut.truncate(cut.len() - 5);
    assert!(npy::from_bytes(&cut, "cut.npy").unwrap_err().to_string().contains("data bytes"));
    assert!(Array::new(vec![2, 2], vec![0.0; 3]).is_err());
    std::fs::remove_dir_all(&dir).ok();
}
