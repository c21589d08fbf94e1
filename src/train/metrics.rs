//! Metrics of a run: one JSON object per line in `metrics.jsonl` and the same rows in
//! `metrics.csv`, with stable names (cleanrl's: `charts/episode_reward`, `losses/critic`,
//! `perf/env_steps_per_s`, ...). The CSV header is fixed by the first row; a later row writes
//! its values under those columns (a missing value empty), and a name the header lacks (a
//! diagnostic such as `log_tensor_grad_norms` turned on at a resume, or a run begun by an older
//! binary that logged fewer names) widens the header.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// One row: (name, value) in the order they should appear.
pub type Row = Vec<(&'static str, f64)>;

/// Writes a run's metrics rows; a resumed run's writer opens its files at its first row.
pub struct MetricsWriter(State);

enum State {
    /// A resumed run's files before its first row: the rows after `cut` (its checkpoint's
    /// env-steps) are still to be dropped. The cut waits, so a resume that fails before it logs
    /// anything (a stale replay file, a config the checkpoint does not fit) leaves both files as
    /// they were.
    Pending {
        jsonl_path: PathBuf,
        csv_path: PathBuf,
        cut: u64,
    },
    Open(Files),
}

struct Files {
    jsonl: BufWriter<File>,
    csv: BufWriter<File>,
    csv_path: PathBuf,
    /// The CSV's columns: `None` until the header is written (from the first row's names, or
    /// read back from the file a resumed run appends to).
    columns: Option<Vec<String>>,
}

impl MetricsWriter {
    /// Open `dir/metrics.jsonl` and `dir/metrics.csv`: afresh (`resumed_at` None), or appending
    /// for a run resumed from a checkpoint taken at `resumed_at` env-steps. A resumed run drops
    /// the rows logged after that checkpoint (a run killed between checkpoints wrote them; the
    /// resumed run logs those steps again) and a last line left without its newline by a kill
    /// mid-write, so no row is glued onto it. It does so at its first row or [`Self::settle`]
    /// (before the run's first checkpoint), not here: until then the files are only checked to
    /// be writable.
    pub fn open(dir: &Path, resumed_at: Option<u64>) -> Result<Self> {
        let (jsonl_path, csv_path) = (dir.join("metrics.jsonl"), dir.join("metrics.csv"));
        Ok(MetricsWriter(match resumed_at {
            None => State::Open(Files {
                jsonl: open_log(&jsonl_path, false)?,
                csv: open_log(&csv_path, false)?,
                csv_path,
                columns: None,
            }),
            Some(cut) => {
                // Appending changes nothing; it only finds an unwritable file now.
                open_log(&jsonl_path, true)?;
                open_log(&csv_path, true)?;
                State::Pending {
                    jsonl_path,
                    csv_path,
                    cut,
                }
            }
        }))
    }

    /// Drop a resumed run's rows after its checkpoint now if that is still pending (the run is
    /// about to write a newer checkpoint, which must not leave older rows to a later resume).
    pub fn settle(&mut self) -> Result<()> {
        self.files().map(|_| ())
    }

    /// The open files; a resumed run's first call drops the rows after its checkpoint.
    fn files(&mut self) -> Result<&mut Files> {
        if let State::Pending {
            jsonl_path,
            csv_path,
            cut,
        } = &self.0
        {
            cut_rows_after(jsonl_path, *cut, |_| Box::new(jsonl_step))?;
            let text = cut_rows_after(csv_path, *cut, csv_step)?;
            // A resumed run keeps the file's columns; a name they lack (a diagnostic turned on
            // at the resume) widens the header when it first appears. No header (an empty
            // file): start it afresh.
            let columns = text
                .lines()
                .next()
                .filter(|h| !h.trim().is_empty())
                .map(|h| h.split(',').map(String::from).collect::<Vec<_>>());
            self.0 = State::Open(Files {
                jsonl: open_log(jsonl_path, true)?,
                csv: open_log(csv_path, columns.is_some())?,
                csv_path: csv_path.clone(),
                columns,
            });
        }
        match &mut self.0 {
            State::Open(f) => Ok(f),
            State::Pending { .. } => unreachable!("opened above"),
        }
    }

    /// Append one row to both files and flush them.
    pub fn write(&mut self, row: &Row) -> Result<()> {
        let mut obj = serde_json::Map::new();
        for (k, v) in row {
            obj.insert(
                (*k).into(),
                serde_json::Number::from_f64(*v).map_or(serde_json::Value::Null, Into::into),
            );
        }
        let f = self.files()?;
        writeln!(f.jsonl, "{}", serde_json::Value::Object(obj))?;
        match &f.columns {
            None => {
                let cols: Vec<String> = row.iter().map(|(k, _)| k.to_string()).collect();
                writeln!(f.csv, "{}", cols.join(","))?;
                f.columns = Some(cols);
            }
            Some(cols) => {
                let new: Vec<String> = row
                    .iter()
                    .map(|(k, _)| k.to_string())
                    .filter(|k| !cols.contains(k))
                    .collect();
                if !new.is_empty() {
                    f.widen_csv(new)?;
                }
            }
        }
        let cols = f.columns.as_ref().expect("set above");
        let line: Vec<String> = cols
            .iter()
            .map(|c| {
                row.iter()
                    .find(|(k, _)| k == c)
                    .map(|(_, v)| {
                        if v.is_finite() {
                            format!("{v}")
                        } else {
                            String::new()
                        }
                    })
                    .unwrap_or_default()
            })
            .collect();
        writeln!(f.csv, "{}", line.join(","))?;
        f.jsonl.flush()?;
        f.csv.flush()?;
        Ok(())
    }
}

impl Files {
    /// Rewrite the CSV (atomically) with the columns `new` appended to its header and each row
    /// padded with empty values to the new width, then go on appending.
    fn widen_csv(&mut self, new: Vec<String>) -> Result<()> {
        self.csv.flush()?;
        let p = &self.csv_path;
        let text =
            std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
        let cols = self.columns.as_mut().expect("widen_csv needs the columns");
        cols.extend(new);
        let mut out = cols.join(",") + "\n";
        for line in text.lines().skip(1) {
            let fields = line.split(',').count();
            out += line;
            out += &",".repeat(cols.len().saturating_sub(fields));
            out += "\n";
        }
        crate::train::checkpoint::write_file_atomic(p, out.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
        self.csv = open_log(p, true)?;
        Ok(())
    }
}

/// A row's `global_step` reader for one file, made from its first line.
type StepOf = Box<dyn Fn(&str) -> Option<f64>>;

/// Rewrite metrics file `p` (atomically, and only if anything goes) without its rows logged
/// after `steps` env-steps and without a last line that lacks its newline; returns the text kept
/// (empty if there is no file). `reader` makes, from the file's first line, what reads a row's
/// `global_step`; a row it cannot read (no such column, a ragged row) is kept.
fn cut_rows_after(p: &Path, steps: u64, reader: impl Fn(&str) -> StepOf) -> Result<String> {
    let text = match std::fs::read_to_string(p) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(String::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", p.display())),
    };
    let whole = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let step = reader(whole.lines().next().unwrap_or(""));
    let mut kept = String::with_capacity(whole.len());
    for line in whole.lines() {
        if step(line).is_some_and(|s| s > steps as f64) {
            continue;
        }
        kept.push_str(line);
        kept.push('\n');
    }
    if kept != text {
        crate::train::checkpoint::write_file_atomic(p, kept.as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(kept)
}

/// A `metrics.jsonl` line's `global_step`.
fn jsonl_step(line: &str) -> Option<f64> {
    serde_json::from_str::<serde_json::Value>(line)
        .ok()?
        .get("global_step")?
        .as_f64()
}

/// The reader of `metrics.csv` rows' `global_step` under the header `header` (None for the
/// header itself and for a row whose width is not the header's).
fn csv_step(header: &str) -> StepOf {
    let header = header.to_string();
    let width = header.split(',').count();
    let col = header.split(',').position(|c| c == "global_step");
    Box::new(move |line: &str| {
        let col = col?;
        let fields: Vec<&str> = line.split(',').collect();
        if line == header || fields.len() != width {
            return None;
        }
        fields[col].parse().ok()
    })
}

/// A metrics file, appended to (a resumed run) or started afresh.
fn open_log(p: &Path, append: bool) -> Result<BufWriter<File>> {
    let f = OpenOptions::new()
        .create(true)
        .append(append)
        .write(true)
        .truncate(!append)
        .open(p)
        .with_context(|| format!("opening {}", p.display()))?;
    Ok(BufWriter::new(f))
}

/// One `metrics.jsonl` row: name → value.
pub type JsonRow = serde_json::Map<String, serde_json::Value>;

/// Read every row of a `metrics.jsonl` (for `reproduce`, `bench update` and tests): (name →
/// value) maps in order; any line that is not a JSON object is an error.
pub fn read_jsonl(path: &Path) -> Result<Vec<JsonRow>> {
    let (rows, cut) = read_jsonl_but_a_cut_last_line(path)?;
    if let Some(line) = cut {
        anyhow::bail!("{}: line {line} is not a JSON object", path.display());
    }
    Ok(rows)
}

/// [`read_jsonl`] for `plot`, which may read a run killed mid-write (or still running): a last
/// line cut short (no newline at its end, not a JSON object) is left out and its line number
/// returned; a bad line anywhere else is still an error.
pub fn read_jsonl_but_a_cut_last_line(path: &Path) -> Result<(Vec<JsonRow>, Option<usize>)> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let lines: Vec<&str> = text.lines().collect();
    let mut rows = Vec::new();
    for (i, l) in lines.iter().enumerate() {
        if l.trim().is_empty() {
            continue;
        }
        match serde_json::from_str(l) {
            Ok(serde_json::Value::Object(m)) => rows.push(m),
            _ if i + 1 == lines.len() && !text.ends_with('\n') => return Ok((rows, Some(i + 1))),
            _ => anyhow::bail!("{}: line {} is not a JSON object", path.display(), i + 1),
        }
    }
    Ok((rows, None))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A resumed run that logs a name the CSV lacks widens its header and pads the earlier rows;
    /// one that logs fewer names leaves those columns empty. The JSONL keeps every row as logged.
    #[test]
    fn a_new_name_at_a_resume_widens_the_csv() {
        let dir = std::env::temp_dir().join(format!("ac2c-metrics-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut w = MetricsWriter::open(&dir, None).unwrap();
        w.write(&vec![("a", 1.0), ("b", 2.0)]).unwrap();
        drop(w);
        let mut w = MetricsWriter::open(&dir, Some(u64::MAX)).unwrap();
        w.write(&vec![("a", 3.0), ("b", 4.0), ("grads/x", 0.5)])
            .unwrap();
        w.write(&vec![("a", 5.0), ("b", f64::NAN), ("grads/x", 0.25)])
            .unwrap();
        drop(w);
        let mut w = MetricsWriter::open(&dir, Some(u64::MAX)).unwrap();
        w.write(&vec![("a", 6.0)]).unwrap();
        drop(w);
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        assert_eq!(csv, "a,b,grads/x\n1,2,\n3,4,0.5\n5,,0.25\n6,,\n");
        let rows = read_jsonl(&dir.join("metrics.jsonl")).unwrap();
        assert_eq!(rows.len(), 4);
        assert_eq!(rows[1]["grads/x"].as_f64(), Some(0.5));
        assert!(!rows[0].contains_key("grads/x") && !rows[3].contains_key("b"));
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A run resumed from a checkpoint at 20 env-steps drops the rows logged after it from both
    /// files (and the line cut mid-write), keeps a row whose step it cannot read, and appends.
    #[test]
    fn a_resume_drops_the_rows_after_its_checkpoint() {
        let dir = std::env::temp_dir().join(format!("ac2c-metrics-after-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("metrics.jsonl"),
            "{\"global_step\":10,\"updates\":5}\n{\"global_step\":20,\"updates\":10}\n\
             {\"updates\":12}\n{\"global_step\":30,\"updates\":15}\n{\"global_st",
        )
        .unwrap();
        std::fs::write(
            dir.join("metrics.csv"),
            "global_step,updates\n10,5\n20,10\n30,15\n40,20\n50,",
        )
        .unwrap();
        // A resume that fails before it logs a row (its writer opened, then dropped) changes
        // neither file: the rows it would have dropped are still there for the next resume.
        let before = |f: &str| std::fs::read_to_string(dir.join(f)).unwrap();
        let (jsonl0, csv0) = (before("metrics.jsonl"), before("metrics.csv"));
        drop(MetricsWriter::open(&dir, Some(20)).unwrap());
        assert_eq!(before("metrics.jsonl"), jsonl0);
        assert_eq!(before("metrics.csv"), csv0);
        let mut w = MetricsWriter::open(&dir, Some(20)).unwrap();
        w.write(&vec![("global_step", 30.0), ("updates", 16.0)])
            .unwrap();
        drop(w);
        assert_eq!(
            std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap(),
            "{\"global_step\":10,\"updates\":5}\n{\"global_step\":20,\"updates\":10}\n\
             {\"updates\":12}\n{\"global_step\":30.0,\"updates\":16.0}\n"
        );
        assert_eq!(
            std::fs::read_to_string(dir.join("metrics.csv")).unwrap(),
            "global_step,updates\n10,5\n20,10\n30,16\n"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Plot's reader leaves out a last line cut short, and only that: a bad line before the
    /// last, or a bad last line that ends with a newline, is an error as in `read_jsonl`.
    #[test]
    fn plot_reads_past_a_cut_last_line_only() {
        let dir = std::env::temp_dir().join(format!("ac2c-metrics-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("metrics.jsonl");
        std::fs::write(&p, "{\"a\":1}\n\n{\"a\":2}\n{\"a\":").unwrap();
        let (rows, cut) = read_jsonl_but_a_cut_last_line(&p).unwrap();
        assert_eq!((rows.len(), cut), (2, Some(4)));
        assert!(read_jsonl(&p).is_err());
        std::fs::write(&p, "{\"a\":1}\n{\"a\":2}").unwrap();
        assert_eq!(read_jsonl_but_a_cut_last_line(&p).unwrap().1, None);
        for bad in ["{\"a\":1}\n{\"a\":\n{\"a\":2}\n", "{\"a\":1}\n{\"a\":\n"] {
            std::fs::write(&p, bad).unwrap();
            let e = read_jsonl_but_a_cut_last_line(&p).unwrap_err().to_string();
            assert!(e.contains("line 2 is not a JSON object"), "{e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// Appending after a crash: a last line cut mid-write is dropped from both files, an empty
    /// CSV gets its header, and rows that already run past a narrower header (written by
    /// earlier code) are padded only to the new width.
    #[test]
    fn appending_mends_a_cut_last_line_an_empty_csv_and_ragged_rows() {
        let dir = std::env::temp_dir().join(format!("ac2c-metrics-cut-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("metrics.jsonl"), "{\"a\":1}\n{\"a\":").unwrap();
        std::fs::write(dir.join("metrics.csv"), "a\n1\n2,").unwrap();
        let mut w = MetricsWriter::open(&dir, Some(u64::MAX)).unwrap();
        w.write(&vec![("a", 3.0)]).unwrap();
        drop(w);
        assert_eq!(read_jsonl(&dir.join("metrics.jsonl")).unwrap().len(), 2);
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        assert_eq!(csv, "a\n1\n3\n");

        std::fs::write(dir.join("metrics.csv"), "").unwrap();
        let mut w = MetricsWriter::open(&dir, Some(u64::MAX)).unwrap();
        w.write(&vec![("a", 4.0), ("b", 5.0)]).unwrap();
        drop(w);
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        assert_eq!(csv, "a,b\n4,5\n");

        // A row of three values under a two-column header, then a third name.
        std::fs::write(dir.join("metrics.csv"), "a,b\n1,2\n3,4,9\n").unwrap();
        let mut w = MetricsWriter::open(&dir, Some(u64::MAX)).unwrap();
        w.write(&vec![("a", 5.0), ("b", 6.0), ("c", 7.0)]).unwrap();
        drop(w);
        let csv = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
        assert_eq!(csv, "a,b,c\n1,2,\n3,4,9\n5,6,7\n");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
