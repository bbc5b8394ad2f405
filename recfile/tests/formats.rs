//! The formats through the public API: round trips bit for bit, the file
//! readable after every flush (and after a kill), the reader's rules and its
//! errors.

use std::io::Write;
use std::path::{Path, PathBuf};

use recfile::files::partial_path;
use recfile::{
    ErrorKind, IO_RECORD, NPY_HEADER_LEN, RECORDING, Recording, SIGNAL, Sample, StreamWriter, read,
    read_only, write_rows,
};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("recfile-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn sample(i: u64) -> Sample {
    Sample {
        seq: i + 1,
        time_s: i as f64 / 20_000.0,
        measurement_um: 0.1 * (i as f64 * 0.37).sin() + 1e-17,
        command_a: -0.3 * i as f64 / 7.0,
        excitation_um: if i.is_multiple_of(3) { 0.0 } else { 1.0 / 3.0 },
        mode: (i % 5) as u32,
        flags: (i % 16) as u32,
    }
}

fn recording(n: u64) -> Recording {
    let mut r = Recording::new();
    for i in 0..n {
        r.push(&sample(i));
    }
    r
}

/// An NPY header as numpy writes it (the test's own, not the writer's).
fn numpy_header(descr: &str, fortran: bool, shape: &str, version: u8) -> Vec<u8> {
    let dict = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    let pre = if version == 1 { 10 } else { 12 };
    let len = (pre + dict.len() + 1).div_ceil(64) * 64 - pre;
    let mut bytes = b"\x93NUMPY".to_vec();
    bytes.extend_from_slice(&[version, 0]);
    if version == 1 {
        bytes.extend_from_slice(&(len as u16).to_le_bytes());
    } else {
        bytes.extend_from_slice(&(len as u32).to_le_bytes());
    }
    bytes.extend_from_slice(dict.as_bytes());
    bytes.resize(pre + len - 1, b' ');
    bytes.push(b'\n');
    bytes
}

/// A version 1.0, C-order NPY file: the header of `descr` and `shape`, then `data_len` zero
/// bytes.
fn npy_file(descr: &str, shape: &str, data_len: usize) -> Vec<u8> {
    let mut bytes = numpy_header(descr, false, shape, 1);
    bytes.resize(bytes.len() + data_len, 0);
    bytes
}

#[test]
fn npy_and_csv_round_trip_bit_for_bit() {
    let r = recording(20_000);
    for name in ["rec.npy", "rec.csv"] {
        let path = temp(name);
        assert_eq!(r.write(&path).unwrap(), 20_000);
        let table = read(&path).unwrap();
        assert_eq!(table.schema(), Some(&RECORDING), "{name}");
        let back = Recording::from_table(table).unwrap();
        assert_eq!(back, r, "{name}");
        assert_eq!(back.sample(7), sample(7));
        assert!(!partial_path(&path).exists());
    }
    let bytes = std::fs::read(temp("rec.npy")).unwrap();
    assert_eq!(bytes.len(), NPY_HEADER_LEN + 20_000 * 7 * 8);
    assert_eq!(&bytes[..10], b"\x93NUMPY\x01\x00\x76\x00");
    let header = std::str::from_utf8(&bytes[10..NPY_HEADER_LEN]).unwrap();
    assert!(
        header.starts_with("{'descr': '<f8', 'fortran_order': False, 'shape': (20000, 7, ), }"),
        "{header}"
    );
    assert!(header.ends_with(" \n"));
    // the data: row after row, little-endian
    assert_eq!(
        &bytes[NPY_HEADER_LEN..NPY_HEADER_LEN + 8],
        &1.0f64.to_le_bytes()
    );
    let csv = std::fs::read_to_string(temp("rec.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("seq,time_s,measurement_um,command_a,excitation_um,mode,flags")
    );
    // integers as integers, floats in their shortest round-trip form
    assert_eq!(lines.next(), Some("1,0,0.00000000000000001,-0,0,0,0"));
    let s = sample(1);
    assert_eq!(
        lines.next().unwrap(),
        format!(
            "2,0.00005,{},{},0.3333333333333333,1,1",
            s.measurement_um, s.command_a
        )
    );
}

/// The guarantee of the streaming writer: after a flush, before the close,
/// the file on disk (under its temporary name) is a well-formed file of
/// exactly the rows flushed; rows written since are not counted.
#[test]
fn a_file_reads_after_every_flush_and_before_the_close() {
    for name in ["live.npy", "live.csv"] {
        let path = temp(name);
        let _ = std::fs::remove_file(&path);
        let mut w = StreamWriter::create(&path, &RECORDING).unwrap();
        let read_partial = || read(&partial_path(&path));
        // before the first flush: a well-formed empty file
        assert!(matches!(
            read_partial().unwrap_err().kind,
            ErrorKind::NoSamples
        ));
        let mut written = 0u64;
        for flush in 1..=3u64 {
            for _ in 0..1000 * flush {
                w.write_row(&sample(written).row()).unwrap();
                written += 1;
            }
            w.flush().unwrap();
            // more rows, not flushed: not on disk yet
            w.write_row(&sample(written).row()).unwrap();
            written += 1;
            let table = read_partial().unwrap();
            assert_eq!(table.rows() as u64, written - 1, "{name} flush {flush}");
            let seq = table.require("seq").unwrap();
            assert_eq!(seq.last(), Some(&((written - 1) as f64)));
            assert!(!path.exists(), "{name}: own name before the finish");
        }
        // more than a chunk between flushes: written out whole by itself
        for _ in 0..recfile::CHUNK_ROWS + 10 {
            w.write_row(&sample(written).row()).unwrap();
            written += 1;
        }
        let on_disk = read_partial().unwrap().rows() as u64;
        assert!(
            on_disk >= written - 10 - 1,
            "{name}: {on_disk} of {written}"
        );
        assert_eq!(w.finish().unwrap(), written);
        assert_eq!(read(&path).unwrap().rows() as u64, written);
        assert!(!partial_path(&path).exists());
    }
}

/// A SIGKILL between the data write and the header rewrite leaves whole rows
/// after the counted ones: the file reads as the rows counted, as numpy reads
/// it. Fewer bytes than counted is an error.
#[test]
fn bytes_after_the_counted_rows_are_not_read_and_missing_ones_are_an_error() {
    let path = temp("killed.npy");
    write_rows(&path, &IO_RECORD, [[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; 3]).unwrap();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap();
    f.write_all(&[0u8; 6 * 8 * 2 + 5]).unwrap();
    drop(f);
    let table = read(&path).unwrap();
    assert_eq!(table.rows(), 3);
    assert_eq!(table.require("disturbance_um").unwrap(), &[6.0; 3]);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..NPY_HEADER_LEN + 2 * 48]).unwrap();
    let e = read(&path).unwrap_err();
    assert!(matches!(
        e.kind,
        ErrorKind::Truncated {
            rows: 3,
            cols: 6,
            needed: 144,
            have: 96
        }
    ));
    assert!(e.to_string().contains("killed.npy: truncated"), "{e}");
}

#[test]
fn a_dropped_writer_leaves_its_rows_under_the_files_name() {
    let path = temp("dropped.npy");
    {
        let mut w = StreamWriter::create(&path, &RECORDING).unwrap();
        for i in 0..10 {
            w.write_row(&sample(i).row()).unwrap();
        }
    }
    assert_eq!(read(&path).unwrap().rows(), 10);
}

#[test]
fn a_failed_write_leaves_the_earlier_file() {
    let path = temp("earlier.npy");
    write_rows(&path, &IO_RECORD, [[0.0; 6]]).unwrap();
    let e = write_rows(&path, &IO_RECORD, [vec![0.0; 6], vec![0.0; 5]]).unwrap_err();
    assert!(matches!(e.kind, ErrorKind::RowWidth { got: 5, .. }), "{e}");
    assert_eq!(read(&path).unwrap().rows(), 1);
    assert!(!partial_path(&path).exists());
}

#[test]
fn npy_of_either_byte_order_and_either_order_and_any_version() {
    // (N, 1), big-endian, Fortran order, version 2.
    let path = temp("be.npy");
    let mut bytes = numpy_header(">f8", true, "(2, 1)", 2);
    bytes.extend_from_slice(&4.0f64.to_be_bytes());
    bytes.extend_from_slice(&(-0.5f64).to_be_bytes());
    std::fs::write(&path, bytes).unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.schema(), Some(&SIGNAL));
    assert_eq!(t.kind(), "one-column NPY");
    assert_eq!(t.require("value").unwrap(), &[4.0, -0.5]);
    // (3, 6) in Fortran order: column after column
    let path = temp("fortran.npy");
    let mut bytes = numpy_header("<f8", true, "(3, 6)", 1);
    for v in 0..18 {
        bytes.extend_from_slice(&f64::from(v).to_le_bytes());
    }
    std::fs::write(&path, bytes).unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.kind(), "plant-sim --record");
    assert_eq!(t.require("seq").unwrap(), &[0.0, 1.0, 2.0]);
    assert_eq!(t.require("disturbance_um").unwrap(), &[15.0, 16.0, 17.0]);
    // 1-D as numpy writes it, and as the writer does
    let path = temp("one.npy");
    write_rows(&path, &SIGNAL, [[1.0], [2.5], [-3.0]]).unwrap();
    let header = std::fs::read(&path).unwrap();
    assert!(String::from_utf8_lossy(&header).contains("'shape': (3, ), }"));
    assert_eq!(
        read(&path).unwrap().require("value").unwrap(),
        &[1.0, 2.5, -3.0]
    );
}

#[test]
fn read_only_keeps_the_columns_asked_for() {
    let path = temp("some.npy");
    write_rows(
        &path,
        &IO_RECORD,
        (1..=4).map(|k| [k as f64, 0.0, 0.0, 0.0, 16.0, 0.01 * k as f64]),
    )
    .unwrap();
    let t = read_only(&path, |_, n| n == "disturbance_um").unwrap();
    assert_eq!(t.names().len(), 6);
    assert_eq!(t.column("seq"), None);
    assert_eq!(t.default_column(), Some("disturbance_um"));
    assert_eq!(
        t.require("disturbance_um").unwrap(),
        &[0.01, 0.02, 0.03, 0.04]
    );
}

#[test]
fn csv_headers_comments_blank_lines_and_any_order() {
    let path = temp("one.csv");
    std::fs::write(&path, "y_um\n1.5\n\n-2e-3\n").unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.default_column(), Some("y_um"));
    assert_eq!(t.schema(), Some(&SIGNAL));
    assert_eq!(t.require("y_um").unwrap(), &[1.5, -0.002]);
    let e = t.require("x").unwrap_err();
    assert!(
        e.to_string().contains("no column `x` (the file has: y_um)"),
        "{e}"
    );
    std::fs::write(&path, "# comment\n1\n2\nNaN\n").unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.names(), ["value"]);
    assert_eq!(t.require("value").unwrap()[..2], [1.0, 2.0]);
    let path = temp("shuffled.csv");
    std::fs::write(
        &path,
        "flags,mode,excitation_um,command_a,measurement_um,time_s,seq\n0,1,0.5,0.25,0.125,0.001,7\n",
    )
    .unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.schema(), Some(&RECORDING));
    assert_eq!(&*t.values("error_um").unwrap(), &[0.375]);
    assert!(t.value_names().contains(&"error_um".to_owned()));
    let r = Recording::from_table(t).unwrap();
    assert_eq!(
        r.sample(0),
        Sample {
            seq: 7,
            time_s: 0.001,
            measurement_um: 0.125,
            command_a: 0.25,
            excitation_um: 0.5,
            mode: 1,
            flags: 0
        }
    );
    // any named columns are a table; not a recording
    let path = temp("named.csv");
    std::fs::write(&path, "seq,\"disturbance_um\"\n1,0.1\n2,0.2\n").unwrap();
    let t = read(&path).unwrap();
    assert_eq!(t.schema(), None);
    assert_eq!(t.default_column(), Some("disturbance_um"));
    let e = Recording::from_table(t).unwrap_err().to_string();
    assert!(e.contains("not the analyzer record's seq, time_s"), "{e}");
}

fn check(name: &str, content: &[u8], needle: &str) {
    let path = temp(name);
    std::fs::write(&path, content).unwrap();
    let e = read(&path).unwrap_err().to_string();
    assert!(e.contains(name), "{e}");
    assert!(e.contains(needle), "{name}: {e}");
}

#[test]
fn errors_name_the_file_and_what_is_wrong() {
    check("bad.npy", b"hello", "not an NPY file");
    check("empty.csv", b"", "no samples");
    check("header-only.csv", b"x\n", "no samples");
    check(
        "text.csv",
        b"1\n2\nabc\n",
        "line 3, column value: `abc` is not a number",
    );
    check(
        "named-text.csv",
        b"a,b\n1,2\n3,x\n",
        "line 3, column b: `x`",
    );
    check(
        "wide.csv",
        b"1,2\n3,4\n",
        "line 1 has 2 columns but no header",
    );
    check(
        "ragged.csv",
        b"a\n1\n2,3\n",
        "line 3 has 2 fields, expected 1",
    );
    check("twice.csv", b"a,a\n1,2\n", "names column `a` twice");
    check("ext.txt", b"1\n", "unknown file type");
    check("short.npy", &npy_file("<f8", "(4,)", 16), "truncated");
    check(
        "shape.npy",
        &npy_file("<f8", "(2, 3)", 48),
        "shape (2, 3): expected (N,) or (N, 1)",
    );
    check(
        "3d.npy",
        &npy_file("<f8", "(2, 3, 1)", 48),
        "shape (2, 3, 1): expected a 1-D signal",
    );
    check(
        "old.npy",
        &npy_file("<f8", "(1, 5)", 40),
        "without the disturbance_um column",
    );
    check(
        "f4.npy",
        &npy_file("<f4", "(2,)", 8),
        "dtype '<f4' is not float64",
    );
    check("zero.npy", &npy_file("<f8", "(0, 7)", 0), "no samples");
    let missing = temp("missing.npy");
    let _ = std::fs::remove_file(&missing);
    let e = read(&missing).unwrap_err();
    assert!(matches!(e.kind, ErrorKind::Read(_)));
    assert!(e.to_string().contains("missing.npy: cannot read"), "{e}");
    let one = temp("one-col.npy");
    write_rows(&one, &SIGNAL, [[1.0]]).unwrap();
    let e = Recording::from_table(read(&one).unwrap()).unwrap_err();
    assert!(
        e.to_string().contains("a single column, not a recording"),
        "{e}"
    );
    let path: &Path = &temp("x.npy");
    let e = StreamWriter::create(&path.with_extension("dat"), &SIGNAL).unwrap_err();
    assert!(
        e.to_string().contains("expected a .npy, .csv or .mcap"),
        "{e}"
    );
    let e = StreamWriter::create(&path.with_extension("mcap"), &SIGNAL).unwrap_err();
    assert!(e.to_string().contains("McapWriter"), "{e}");
}
