//! NRRD (teem's "nearly raw raster data"): attached (`.nrrd`) and detached (`.nhdr`) headers,
//! raw and gzip encodings, either byte order. Fields that would change the meaning of the data
//! and that we do not implement are refused by name rather than ignored.

use super::stream::{Endian, SampleType};
use super::stream::{open_payload, SampleStream};
use super::{VolumeError, VolumeInfo};
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

/// Fields that describe the data without changing how its bytes map to samples.
const IGNORED_FIELDS: &[&str] = &[
    "content", "kinds", "units", "labels", "centers", "centerings", "space units", "measurement frame",
    "min", "max", "old min", "oldmin", "old max", "oldmax", "thicknesses", "axis mins", "axismins",
    "axis maxs", "axismaxs", "sample units", "sampleunits", "space", "space dimension", "number",
];

/// Longest header we read (1 MiB): a file without the blank line that ends a header is not NRRD.
const MAX_HEADER: u64 = 1 << 20;

/// The fields of a header, as written (checked for form, not yet against each other).
struct Fields {
    dtype: Option<SampleType>,
    dimension: Option<usize>,
    sizes: Option<Vec<i64>>,
    spacings: Option<Vec<f64>>,
    origin: [f64; 3],
    endian: Option<Endian>,
    /// Whether the data are gzip-compressed.
    encoding: Option<bool>,
    data_file: Option<String>,
    byte_skip: i64,
    line_skip: i64,
    /// Whether the blank line that ends an attached header was met.
    ended: bool,
    /// Bytes of the header, where attached data begin.
    header_bytes: u64,
}

/// Reads the header of `path`, field by field.
fn read_fields(path: &Path) -> Result<Fields, VolumeError> {
    let bad = |detail: String| VolumeError::Header { file: path.to_path_buf(), detail };
    let unsupported = |what: String| VolumeError::Unsupported { file: path.to_path_buf(), what };
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };

    let file = std::fs::File::open(path).map_err(io)?;
    let mut reader = BufReader::new(file).take(MAX_HEADER);
    let mut header_bytes = 0u64;
    let mut line = String::new();
    let mut next_line = |reader: &mut std::io::Take<BufReader<std::fs::File>>, line: &mut String| -> Result<bool, VolumeError> {
        line.clear();
        let n = reader.read_line(line).map_err(io)?;
        header_bytes += n as u64;
        Ok(n > 0)
    };
    if !next_line(&mut reader, &mut line)? || !line.starts_with("NRRD000") {
        return Err(bad("does not start with the NRRD magic (NRRD000x)".into()));
    }
    let mut dtype = None;
    let mut dimension = None;
    let mut sizes: Option<Vec<i64>> = None;
    let mut spacings: Option<Vec<f64>> = None;
    let mut origin = [0.0f64; 3];
    let mut endian = None;
    let mut encoding = None;
    let mut data_file: Option<String> = None;
    let mut byte_skip = 0i64;
    let mut line_skip = 0i64;
    let mut ended = false;
    while next_line(&mut reader, &mut line)? {
        let l = line.trim_end_matches(['\n', '\r']);
        if l.is_empty() {
            ended = true;
            break;
        }
        if l.starts_with('#') || l.contains(":=") {
            continue;
        }
        let Some((key, value)) = l.split_once(": ") else {
            return Err(bad(format!("line {l:?} is not 'field: value'")));
        };
        let key = key.trim().to_ascii_lowercase();
        let value = value.trim();
        match key.as_str() {
            "type" => {
                dtype = Some(parse_type(value).ok_or_else(|| unsupported(format!("NRRD type '{value}'")))?);
            }
            "dimension" => dimension = Some(value.parse::<usize>().map_err(|_| bad(format!("dimension '{value}'")))?),
            "sizes" => {
                sizes = Some(
                    value
                        .split_whitespace()
                        .map(|s| s.parse::<i64>().map_err(|_| bad(format!("size '{s}'"))))
                        .collect::<Result<_, _>>()?,
                )
            }
            "spacings" => {
                spacings = Some(
                    value
                        .split_whitespace()
                        .map(|s| if s == "nan" || s == "NaN" { Ok(1.0) } else { s.parse::<f64>() })
                        .collect::<Result<_, _>>()
                        .map_err(|_| bad(format!("spacings '{value}'")))?,
                )
            }
            "space directions" => spacings = Some(parse_space_directions(value).map_err(|d| bad(d))?),
            "space origin" => {
                let v = parse_vector(value).map_err(|d| bad(format!("space origin: {d}")))?;
                if v.len() != 3 {
                    return Err(bad("space origin must have 3 components".into()));
                }
                origin = [v[0], v[1], v[2]];
            }
            "endian" => {
                endian = Some(match value {
                    "little" => Endian::Little,
                    "big" => Endian::Big,
                    _ => return Err(bad(format!("endian '{value}'"))),
                })
            }
            "encoding" => {
                encoding = Some(match value {
                    "raw" => false,
                    "gzip" | "gz" => true,
                    _ => return Err(unsupported(format!("NRRD encoding '{value}' (raw and gzip are supported)"))),
                })
            }
            "data file" | "datafile" => {
                if value.starts_with("LIST") || value.split_whitespace().count() > 1 {
                    return Err(unsupported(format!("NRRD field 'data file: {value}' (multi-file data)")));
                }
                data_file = Some(value.to_string())
            }
            "byte skip" | "byteskip" => byte_skip = value.parse().map_err(|_| bad(format!("byte skip '{value}'")))?,
            "line skip" | "lineskip" => line_skip = value.parse().map_err(|_| bad(format!("line skip '{value}'")))?,
            k if IGNORED_FIELDS.contains(&k) => {}
            _ => return Err(unsupported(format!("NRRD field '{key}'"))),
        }
    }
    Ok(Fields { dtype, dimension, sizes, spacings, origin, endian, encoding, data_file, byte_skip, line_skip, ended, header_bytes })
}

/// Opens a NRRD file (attached `.nrrd` or detached `.nhdr`, raw or gzip, either byte order).
pub fn open_nrrd(path: &Path) -> Result<SampleStream, VolumeError> {
    let bad = |detail: String| VolumeError::Header { file: path.to_path_buf(), detail };
    let unsupported = |what: String| VolumeError::Unsupported { file: path.to_path_buf(), what };
    let Fields { dtype, dimension, sizes, spacings, origin, endian, encoding, data_file, byte_skip, line_skip, ended, header_bytes } = read_fields(path)?;
    if !ended && data_file.is_none() {
        return Err(bad("header has no blank line before the data".into()));
    }
    let dtype = dtype.ok_or_else(|| bad("no 'type' field".into()))?;
    let sizes = sizes.ok_or_else(|| bad("no 'sizes' field".into()))?;
    let dimension = dimension.ok_or_else(|| bad("no 'dimension' field".into()))?;
    if sizes.len() != dimension {
        return Err(bad(format!("dimension is {dimension} but sizes has {} entries", sizes.len())));
    }
    // A 4-D file whose extra leading axis has size 1 is still a scalar volume.
    let (sizes, spacings) = match dimension {
        3 => (sizes, spacings),
        4 if sizes[0] == 1 => (sizes[1..].to_vec(), spacings.map(|s| s[s.len().saturating_sub(3)..].to_vec())),
        _ => return Err(unsupported(format!("NRRD with dimension {dimension} and sizes {sizes:?} (scalar 3-D volumes only)"))),
    };
    if sizes.iter().any(|&s| s <= 0 || s > u32::MAX as i64) {
        return Err(VolumeError::Dims { file: path.to_path_buf(), dims: sizes, detail: "sizes must be positive".into() });
    }
    let spacing = match spacings {
        Some(s) if s.len() == 3 => [s[0], s[1], s[2]],
        Some(s) => return Err(bad(format!("{} spacings for 3 axes", s.len()))),
        None => [1.0; 3],
    };
    let endian = if dtype.size() > 1 {
        endian.ok_or_else(|| bad("multi-byte type without an 'endian' field".into()))?
    } else {
        Endian::Little
    };
    let gzip = encoding.ok_or_else(|| bad("no 'encoding' field".into()))?;
    let info = VolumeInfo { dims: [sizes[0] as usize, sizes[1] as usize, sizes[2] as usize], spacing, origin };
    let n = info.validate(path)?;
    let bytes = n * dtype.size() as u64;
    let (payload_path, input) = open_data(path, data_file, (header_bytes, byte_skip, line_skip), gzip, bytes)?;
    Ok(SampleStream::new(info, &payload_path, input, dtype, endian, 1.0, 0.0))
}

/// The data of `path` (attached after `header_bytes`, or in `data_file` beside it), past
/// `line_skip` lines and `byte_skip` bytes: where they are, and a reader of their `bytes`.
fn open_data(path: &Path, data_file: Option<String>, (header_bytes, byte_skip, line_skip): (u64, i64, i64), gzip: bool, bytes: u64) -> Result<(PathBuf, Box<dyn Read + Send>), VolumeError> {
    let unsupported = |what: String| VolumeError::Unsupported { file: path.to_path_buf(), what };
    let io = |e| VolumeError::Io { file: path.to_path_buf(), source: e };
    if byte_skip < 0 {
        return Err(unsupported("NRRD 'byte skip: -1' (data at the end of the file)".into()));
    }
    let (payload_path, skip): (PathBuf, u64) = match data_file {
        Some(name) => {
            let p = Path::new(&name);
            let p = if p.is_absolute() { p.to_path_buf() } else { path.parent().unwrap_or(Path::new(".")).join(p) };
            (p, 0)
        }
        None => (path.to_path_buf(), header_bytes),
    };
    let mut skip = skip;
    if line_skip > 0 {
        let f = std::fs::File::open(&payload_path).map_err(|e| VolumeError::Io { file: payload_path.clone(), source: e })?;
        let mut r = BufReader::new(f);
        std::io::Seek::seek(&mut r, std::io::SeekFrom::Start(skip)).map_err(io)?;
        let mut l = Vec::new();
        for _ in 0..line_skip {
            l.clear();
            skip += r.read_until(b'\n', &mut l).map_err(io)? as u64;
        }
    }
    // NRRD applies byte skip to the decompressed stream for gzip; to the file for raw.
    let input: Box<dyn Read + Send> = if gzip {
        let mut inner = open_payload(&payload_path, skip, true, bytes)?;
        if byte_skip > 0 {
            let copied = std::io::copy(&mut (&mut inner).take(byte_skip as u64), &mut std::io::sink())
                .map_err(|e| VolumeError::Io { file: payload_path.clone(), source: e })?;
            if copied < byte_skip as u64 {
                return Err(VolumeError::Truncated { file: payload_path, got: copied, expected: bytes + byte_skip as u64 });
            }
        }
        inner
    } else {
        open_payload(&payload_path, skip + byte_skip as u64, false, bytes)?
    };
    Ok((payload_path, input))
}

fn parse_type(v: &str) -> Option<SampleType> {
    Some(match v {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => SampleType::U8,
        "signed char" | "int8" | "int8_t" => SampleType::I8,
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => SampleType::U16,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => SampleType::I16,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => SampleType::U32,
        "int" | "signed int" | "int32" | "int32_t" => SampleType::I32,
        "float" => SampleType::F32,
        "double" => SampleType::F64,
        _ => return None,
    })
}

fn parse_vector(s: &str) -> Result<Vec<f64>, String> {
    let s = s.trim();
    let inner = s.strip_prefix('(').and_then(|s| s.strip_suffix(')')).ok_or_else(|| format!("'{s}' is not (a,b,c)"))?;
    inner.split(',').map(|t| t.trim().parse::<f64>().map_err(|_| format!("'{t}' is not a number"))).collect()
}

/// Space directions give a vector per axis; we accept axis-aligned ones (the diagonal), the
/// common case for scanners, and take their lengths as spacings.
fn parse_space_directions(v: &str) -> Result<Vec<f64>, String> {
    let mut out = Vec::new();
    for (axis, tok) in v.split_whitespace().filter(|t| *t != "none").enumerate() {
        let vec = parse_vector(tok)?;
        if vec.len() != 3 {
            return Err("space directions must be 3-vectors".into());
        }
        let off_axis: f64 = vec.iter().enumerate().filter(|(i, _)| *i != axis).map(|(_, x)| x.abs()).sum();
        let len = vec.iter().map(|x| x * x).sum::<f64>().sqrt();
        if off_axis > 1e-6 * len {
            return Err(format!("space direction {tok} is not axis-aligned (oblique grids are not supported)"));
        }
        out.push(len);
    }
    Ok(out)
}
