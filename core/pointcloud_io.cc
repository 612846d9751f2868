#include "core/pointcloud_io.h"

#include <pcl/PCLPointCloud2.h>
#include <pcl/io/pcd_io.h>
#include <pcl/point_cloud.h>
#include <pcl/point_types.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cctype>
#include <cerrno>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <exception>
#include <filesystem>
#include <fstream>
#include <iterator>
#include <limits>
#include <optional>
#include <string>
#include <vector>

#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_split.h"

namespace roadcalib {
namespace {

// The packed and .xyzi layouts are little-endian and are copied with memcpy.
static_assert(std::endian::native == std::endian::little, "roadcalib assumes a little-endian host");
constexpr size_t kXyziBytes = 16;

// A read point: kept when its position is finite (a non-finite intensity, which some drivers
// write for a weak return, becomes 0 and is counted), else dropped and counted.
bool Keep(PointXYZI* p, int64_t* intensity_zeroed) {
  if (!std::isfinite(p->x) || !std::isfinite(p->y) || !std::isfinite(p->z)) return false;
  if (!std::isfinite(p->intensity)) {
    p->intensity = 0;
    ++*intensity_zeroed;
  }
  return true;
}

// Distinguishes "missing" (NOT_FOUND) and "unreadable" (PERMISSION_DENIED, ...) from a file
// that opens but does not parse, which PCL reports only as -1.
absl::Status CheckReadable(const std::string& path) {
  std::error_code ec;
  const std::filesystem::file_status st = std::filesystem::status(path, ec);
  if (!std::filesystem::exists(st)) {
    return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  }
  if (!std::filesystem::is_regular_file(st)) {
    return absl::InvalidArgumentError(absl::StrCat(path, ": not a regular file"));
  }
  std::FILE* f = std::fopen(path.c_str(), "rb");
  if (f == nullptr) return absl::ErrnoToStatus(errno, path);
  std::fclose(f);
  return absl::OkStatus();
}

// One PCD field as a float. PCL keeps the file's bytes in host order (binary files are native
// little-endian, ASCII is parsed into the declared type).
struct FieldReader {
  uint32_t offset = 0;
  uint8_t datatype = 0;

  float Read(const uint8_t* point) const {
    const uint8_t* p = point + offset;
    switch (datatype) {
      case pcl::PCLPointField::INT8:
        return Get<int8_t>(p);
      case pcl::PCLPointField::UINT8:
        return Get<uint8_t>(p);
      case pcl::PCLPointField::INT16:
        return Get<int16_t>(p);
      case pcl::PCLPointField::UINT16:
        return Get<uint16_t>(p);
      case pcl::PCLPointField::INT32:
        return Get<int32_t>(p);
      case pcl::PCLPointField::UINT32:
        return Get<uint32_t>(p);
      case pcl::PCLPointField::INT64:
        return Get<int64_t>(p);
      case pcl::PCLPointField::UINT64:
        return Get<uint64_t>(p);
      case pcl::PCLPointField::FLOAT32:
        return Get<float>(p);
      case pcl::PCLPointField::FLOAT64:
        return Get<double>(p);
    }
    return std::numeric_limits<float>::quiet_NaN();  // unreachable: FindField checked the type
  }

  template <typename T>
  static float Get(const uint8_t* p) {
    T v;
    std::memcpy(&v, p, sizeof(T));
    return static_cast<float>(v);
  }
};

size_t TypeSize(uint8_t datatype) {
  switch (datatype) {
    case pcl::PCLPointField::INT8:
    case pcl::PCLPointField::UINT8:
      return 1;
    case pcl::PCLPointField::INT16:
    case pcl::PCLPointField::UINT16:
      return 2;
    case pcl::PCLPointField::INT32:
    case pcl::PCLPointField::UINT32:
    case pcl::PCLPointField::FLOAT32:
      return 4;
    case pcl::PCLPointField::INT64:
    case pcl::PCLPointField::UINT64:
    case pcl::PCLPointField::FLOAT64:
      return 8;
  }
  return 0;
}

// nullopt when the field is absent; DATA_LOSS when it is present but unusable.
absl::StatusOr<std::optional<FieldReader>> FindField(const pcl::PCLPointCloud2& cloud,
                                                     const std::string& name,
                                                     const std::string& path) {
  for (const pcl::PCLPointField& f : cloud.fields) {
    if (f.name != name) continue;
    const size_t size = TypeSize(f.datatype);
    if (size == 0) {
      return absl::DataLossError(absl::StrCat(path, ": field '", name, "' has unknown type ",
                                              static_cast<int>(f.datatype)));
    }
    if (f.count < 1 || f.offset + size > cloud.point_step) {
      return absl::DataLossError(absl::StrCat(
          path, ": field '", name, "' does not fit in a point of ", cloud.point_step, " bytes"));
    }
    return std::optional<FieldReader>(FieldReader{f.offset, f.datatype});
  }
  return std::optional<FieldReader>();
}

absl::StatusOr<PointCloud> ConvertCloud(const pcl::PCLPointCloud2& cloud, const std::string& path,
                                        ReadCloudStats* stats) {
  FieldReader xyz[3];
  const char* const names[3] = {"x", "y", "z"};
  for (int i = 0; i < 3; ++i) {
    absl::StatusOr<std::optional<FieldReader>> f = FindField(cloud, names[i], path);
    if (!f.ok()) return f.status();
    if (!f->has_value()) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": no field '", names[i], "'; a cloud needs x, y and z"));
    }
    xyz[i] = **f;
  }
  absl::StatusOr<std::optional<FieldReader>> intensity = FindField(cloud, "intensity", path);
  if (!intensity.ok()) return intensity.status();

  const uint64_t width = cloud.width, height = cloud.height;
  // PCL checks sizes for binary files; this guards the ASCII path and anything unexpected.
  if (height > 0 &&
      (cloud.row_step < width * cloud.point_step ||
       cloud.data.size() < (height - 1) * cloud.row_step + width * cloud.point_step)) {
    return absl::DataLossError(absl::StrCat(path, ": ", cloud.data.size(), " bytes of data for ",
                                            width, " x ", height, " points"));
  }
  PointCloud out;
  out.reserve(width * height);
  int64_t dropped = 0, intensity_zeroed = 0;
  for (uint64_t row = 0; row < height; ++row) {
    for (uint64_t col = 0; col < width; ++col) {
      const uint8_t* point = cloud.data.data() + row * cloud.row_step + col * cloud.point_step;
      PointXYZI p;
      p.x = xyz[0].Read(point);
      p.y = xyz[1].Read(point);
      p.z = xyz[2].Read(point);
      p.intensity = intensity->has_value() ? (*intensity)->Read(point) : 0.0f;
      if (Keep(&p, &intensity_zeroed)) {
        out.push_back(p);
      } else {
        ++dropped;
      }
    }
  }
  if (stats != nullptr) {
    stats->points_read = static_cast<int64_t>(width * height);
    stats->non_finite_dropped = dropped;
    stats->non_finite_intensity_zeroed = intensity_zeroed;
    stats->has_intensity = intensity->has_value();
  }
  return out;
}

// What ReadPcd needs to know about a PCD header before PCL sees the file.
struct PcdHeader {
  std::vector<std::string> fields;
  uint64_t point_step = 0;  // bytes a point, binary layout
  uint64_t values_per_point = 0;
  uint64_t points = 0;
  std::string data;  // ascii, binary or binary_compressed
  uint64_t data_offset = 0;  // the body's first byte
  int data_line = 0;         // the DATA line's number (1-based)
};

// PCL 1.13 crashes (SIGSEGV) on some malformed headers, e.g. an empty file or one without FIELDS
// and DATA, and allocates whatever a header declares. So the header is checked here first: every
// keyword known, FIELDS/SIZE/TYPE/COUNT consistent, POINTS = WIDTH * HEIGHT, a DATA line, and a
// point count the file's size can hold.
absl::StatusOr<PcdHeader> ReadPcdHeader(const std::string& path) {
  constexpr size_t kMaxHeaderBytes = 1 << 20;
  std::error_code ec;
  const uint64_t file_size = std::filesystem::file_size(path, ec);
  if (ec) return absl::ErrnoToStatus(ec.value(), path);
  std::ifstream in(path, std::ios::binary);
  auto loss = [&path](const std::string& why) {
    return absl::DataLossError(absl::StrCat(path, ": not a valid PCD file: ", why));
  };
  PcdHeader h;
  std::vector<std::string> sizes, types, counts;
  std::optional<uint64_t> width, height, points;
  size_t consumed = 0;
  std::string line;
  int line_no = 0;
  while (h.data.empty()) {
    if (!std::getline(in, line)) {
      return loss(file_size == 0 ? "empty file" : "the header has no DATA line");
    }
    ++line_no;
    consumed += line.size() + 1;
    if (consumed > kMaxHeaderBytes) return loss("no DATA line in the first 1 MiB");
    const std::vector<std::string> tok =
        absl::StrSplit(line, absl::ByAnyChar(" \t\r"), absl::SkipEmpty());
    if (tok.empty() || tok[0][0] == '#') continue;
    const std::string& key = tok[0];
    const std::vector<std::string> args(tok.begin() + 1, tok.end());
    auto one_uint = [&](std::optional<uint64_t>* out) -> absl::Status {
      uint64_t v = 0;
      if (args.size() != 1 || !absl::SimpleAtoi(args[0], &v)) {
        return loss(absl::StrCat("line ", line_no, ": ", key, " needs one non-negative integer"));
      }
      *out = v;
      return absl::OkStatus();
    };
    absl::Status st;
    if (key == "VERSION" || key == "VIEWPOINT") {
      // Not needed here; PCL checks them.
    } else if (key == "FIELDS" || key == "COLUMNS") {
      h.fields = args;
    } else if (key == "SIZE") {
      sizes = args;
    } else if (key == "TYPE") {
      types = args;
    } else if (key == "COUNT") {
      counts = args;
    } else if (key == "WIDTH") {
      st = one_uint(&width);
    } else if (key == "HEIGHT") {
      st = one_uint(&height);
    } else if (key == "POINTS") {
      st = one_uint(&points);
    } else if (key == "DATA") {
      if (args.size() != 1 ||
          (args[0] != "ascii" && args[0] != "binary" && args[0] != "binary_compressed")) {
        return loss(absl::StrCat("line ", line_no,
                                 ": DATA must be ascii, binary or "
                                 "binary_compressed"));
      }
      h.data = args[0];
      h.data_offset = consumed;
      h.data_line = line_no;
    } else {
      return loss(
          absl::StrCat("line ", line_no, ": unknown header keyword '", key.substr(0, 40), "'"));
    }
    if (!st.ok()) return st;
  }
  if (h.fields.empty()) return loss("no FIELDS");
  if (sizes.size() != h.fields.size() || types.size() != h.fields.size() ||
      (!counts.empty() && counts.size() != h.fields.size())) {
    return loss(absl::StrCat(h.fields.size(), " FIELDS but ", sizes.size(), " SIZE, ", types.size(),
                             " TYPE and ", counts.size(), " COUNT entries"));
  }
  for (size_t i = 0; i < h.fields.size(); ++i) {
    uint64_t size = 0, count = 1;
    if (!absl::SimpleAtoi(sizes[i], &size) || (size != 1 && size != 2 && size != 4 && size != 8)) {
      return loss(absl::StrCat("field '", h.fields[i], "': SIZE '", sizes[i], "'"));
    }
    if (types[i] != "I" && types[i] != "U" && types[i] != "F") {
      return loss(absl::StrCat("field '", h.fields[i], "': TYPE '", types[i], "'"));
    }
    if (!counts.empty() && (!absl::SimpleAtoi(counts[i], &count) || count < 1 || count > 4096)) {
      return loss(absl::StrCat("field '", h.fields[i], "': COUNT '", counts[i], "'"));
    }
    h.point_step += size * count;
    h.values_per_point += count;
  }
  if (!width.has_value() || !points.has_value()) return loss("no WIDTH or no POINTS");
  if (height.value_or(1) == 0 || *width > (uint64_t{1} << 32) ||
      height.value_or(1) > (uint64_t{1} << 32) || *points != *width * height.value_or(1)) {
    return loss(absl::StrCat("POINTS ", *points, " is not WIDTH ", *width, " x HEIGHT ",
                             height.value_or(1)));
  }
  h.points = *points;
  // The smallest body that can hold the declared points: binary is exact, ASCII needs at least
  // two characters a value, and LZF expands at most ~100-fold.
  const uint64_t body = file_size - std::min<uint64_t>(file_size, consumed);
  const uint64_t max_points = h.data == "binary"  ? body / h.point_step
                              : h.data == "ascii" ? body / (2 * h.values_per_point)
                                                  : 128 * body / h.point_step;
  if (h.points > max_points) {
    return loss(absl::StrCat("the header declares ", h.points, " points but the ", body,
                             "-byte body holds at most ", max_points, " (truncated?)"));
  }
  return h;
}

// PCL reads an ASCII body leniently: a row with too few or too many values, or a word where a
// number belongs, is logged on stderr (by point index, not line) or read as 0, and the file
// counts as read. Every row is checked here instead: the header's number of values, each a
// number (nan and inf included), and as many rows as POINTS. DATA_LOSS names the line.
absl::Status CheckPcdAsciiBody(const std::string& path, const PcdHeader& h) {
  std::ifstream in(path, std::ios::binary);
  in.seekg(static_cast<std::streamoff>(h.data_offset));
  std::string line;
  uint64_t rows = 0;
  for (int line_no = h.data_line + 1; std::getline(in, line); ++line_no) {
    const std::vector<absl::string_view> values =
        absl::StrSplit(line, absl::ByAnyChar(" \t\r"), absl::SkipEmpty());
    if (values.empty()) continue;
    if (values.size() != h.values_per_point) {
      return absl::DataLossError(absl::StrCat(path, ":", line_no, ": ", values.size(),
                                              " value(s); the header's FIELDS need ",
                                              h.values_per_point, " a point"));
    }
    for (absl::string_view v : values) {
      double unused;
      if (!absl::SimpleAtod(v, &unused)) {
        return absl::DataLossError(
            absl::StrCat(path, ":", line_no, ": '", v.substr(0, 40), "' is not a number"));
      }
    }
    if (++rows > h.points) break;
  }
  if (rows > h.points) {
    return absl::DataLossError(
        absl::StrCat(path, ": more point rows than the header's POINTS ", h.points));
  }
  if (rows < h.points) {
    return absl::DataLossError(absl::StrCat(path, ": ", rows,
                                            " point row(s) where the header declares POINTS ",
                                            h.points, " (truncated?)"));
  }
  return absl::OkStatus();
}

std::string Extension(const std::string& path) {
  std::string ext = std::filesystem::path(path).extension().string();
  std::transform(ext.begin(), ext.end(), ext.begin(),
                 [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return ext;
}

// A temporary sibling of `path`, unique within the process and across processes.
std::string TempSibling(const std::string& path) {
  static std::atomic<uint64_t> counter{0};
  return absl::StrCat(path, ".tmp.", ::getpid(), ".", counter.fetch_add(1));
}

}  // namespace

absl::StatusOr<PointCloud> ReadPcd(const std::string& path, ReadCloudStats* stats) {
  if (absl::Status s = CheckReadable(path); !s.ok()) return s;
  absl::StatusOr<PcdHeader> header = ReadPcdHeader(path);
  if (!header.ok()) return header.status();
  const auto has = [&](const char* name) {
    return std::find(header->fields.begin(), header->fields.end(), name) != header->fields.end();
  };
  for (const char* name : {"x", "y", "z"}) {
    if (!has(name)) {
      return absl::InvalidArgumentError(
          absl::StrCat(path, ": no field '", name, "'; a cloud needs x, y and z"));
    }
  }
  if (header->data == "binary_compressed" && has("_")) {
    // PCL's own writer drops padding fields from compressed files, and its reader misreads the
    // ones other tools write (measured: half the points wrong, no error), so refuse them here.
    return absl::InvalidArgumentError(absl::StrCat(
        path,
        ": binary_compressed with padding fields ('_') is not read correctly by PCL; save the scan "
        "as binary or ascii, or compressed without padding"));
  }
  if (header->points == 0) {
    // Nothing for PCL to do, and an empty body is one of the inputs it mishandles.
    if (stats != nullptr) *stats = {0, 0, has("intensity")};
    return PointCloud();
  }
  if (header->data == "ascii") {
    if (absl::Status s = CheckPcdAsciiBody(path, *header); !s.ok()) return s;
  }
  pcl::PCLPointCloud2 cloud;
  try {
    // PCL logs its own reason on stderr; it returns only -1 here.
    if (pcl::io::loadPCDFile(path, cloud) != 0) {
      return absl::DataLossError(
          absl::StrCat(path, ": not a readable PCD file (corrupt, truncated or not PCD)"));
    }
  } catch (const std::exception& e) {
    return absl::DataLossError(absl::StrCat(path, ": PCL: ", e.what()));
  }
  return ConvertCloud(cloud, path, stats);
}

absl::StatusOr<PointCloud> ReadXyzi(const std::string& path, ReadCloudStats* stats) {
  if (absl::Status s = CheckReadable(path); !s.ok()) return s;
  std::ifstream in(path, std::ios::binary);
  std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  if (in.bad()) return absl::DataLossError(absl::StrCat(path, ": read error"));
  if (bytes.size() % kXyziBytes != 0) {
    return absl::DataLossError(absl::StrCat(path, ": ", bytes.size(),
                                            " bytes is not a whole number of 16-byte points "
                                            "(truncated?)"));
  }
  const size_t n = bytes.size() / kXyziBytes;
  PointCloud out;
  out.reserve(n);
  int64_t intensity_zeroed = 0;
  for (size_t i = 0; i < n; ++i) {
    PointXYZI p;
    std::memcpy(&p, bytes.data() + i * kXyziBytes, kXyziBytes);
    if (Keep(&p, &intensity_zeroed)) out.push_back(p);
  }
  if (stats != nullptr) {
    stats->points_read = static_cast<int64_t>(n);
    stats->non_finite_dropped = static_cast<int64_t>(n - out.size());
    stats->non_finite_intensity_zeroed = intensity_zeroed;
    stats->has_intensity = true;
  }
  return out;
}

absl::StatusOr<PointCloud> ReadCloud(const std::string& path, ReadCloudStats* stats) {
  const std::string ext = Extension(path);
  if (ext == ".pcd") return ReadPcd(path, stats);
  if (ext == ".xyzi") return ReadXyzi(path, stats);
  return absl::InvalidArgumentError(
      absl::StrCat(path, ": unknown extension '", ext, "'; expected .pcd or .xyzi"));
}

absl::Status WritePcd(const std::string& path, const PointCloud& cloud, PcdEncoding encoding) {
  if (encoding != PcdEncoding::kAscii && encoding != PcdEncoding::kBinary &&
      encoding != PcdEncoding::kBinaryCompressed) {
    return absl::InvalidArgumentError(
        absl::StrCat("encoding: unknown PcdEncoding value ", static_cast<int>(encoding)));
  }
  pcl::PointCloud<pcl::PointXYZI> pc;
  pc.resize(cloud.size());
  pc.width = static_cast<uint32_t>(cloud.size());
  pc.height = 1;
  pc.is_dense = std::all_of(cloud.begin(), cloud.end(), [](const PointXYZI& p) {
    return std::isfinite(p.x) && std::isfinite(p.y) && std::isfinite(p.z) &&
           std::isfinite(p.intensity);
  });
  for (size_t i = 0; i < cloud.size(); ++i) {
    pc[i].x = cloud[i].x;
    pc[i].y = cloud[i].y;
    pc[i].z = cloud[i].z;
    pc[i].intensity = cloud[i].intensity;
  }

  const std::string tmp = TempSibling(path);
  // Open it once ourselves: PCL reports a failed open only as -1 or a bare exception, while errno
  // says whether the directory is missing or not writable.
  std::FILE* probe = std::fopen(tmp.c_str(), "wb");
  if (probe == nullptr) return absl::ErrnoToStatus(errno, path);
  std::fclose(probe);

  int rc = -1;
  std::string pcl_error;
  try {
    pcl::PCDWriter writer;
    switch (encoding) {
      case PcdEncoding::kAscii:
        rc = writer.writeASCII(tmp, pc, /*precision=*/9);
        break;
      case PcdEncoding::kBinary:
        rc = writer.writeBinary(tmp, pc);
        break;
      case PcdEncoding::kBinaryCompressed:
        rc = writer.writeBinaryCompressed(tmp, pc);
        break;
    }
  } catch (const std::exception& e) {
    pcl_error = e.what();
  }
  std::error_code ec;
  if (rc != 0 || !pcl_error.empty()) {
    std::filesystem::remove(tmp, ec);
    return absl::InternalError(absl::StrCat(path, ": PCL could not write the cloud",
                                            pcl_error.empty() ? "" : ": ", pcl_error));
  }
  std::filesystem::rename(tmp, path, ec);
  if (ec) {
    std::filesystem::remove(tmp, ec);
    return absl::ErrnoToStatus(ec.value(), absl::StrCat(path, ": rename"));
  }
  return absl::OkStatus();
}

absl::Status WritePcdBinary(const std::string& path, const PointCloud& cloud) {
  return WritePcd(path, cloud, PcdEncoding::kBinary);
}

std::string PackXyzi(const PointCloud& cloud) {
  static_assert(sizeof(PointXYZI) == kXyziBytes, "PointXYZI must be 4 packed floats");
  std::string bytes(cloud.size() * kXyziBytes, '\0');
  if (!cloud.empty()) std::memcpy(bytes.data(), cloud.data(), bytes.size());
  return bytes;
}

absl::StatusOr<PointCloud> UnpackXyzi(const std::string& bytes) {
  if (bytes.size() % kXyziBytes != 0) {
    return absl::InvalidArgumentError(absl::StrCat(
        "bytes: size ", bytes.size(), " is not a multiple of 16 (float32 x, y, z, intensity)"));
  }
  PointCloud out(bytes.size() / kXyziBytes);
  if (!out.empty()) std::memcpy(out.data(), bytes.data(), bytes.size());
  int64_t intensity_zeroed = 0;  // as the file readers do
  for (size_t i = 0; i < out.size(); ++i) {
    if (!Keep(&out[i], &intensity_zeroed)) {
      return absl::InvalidArgumentError(absl::StrCat("bytes: point ", i, " is not finite (",
                                                     out[i].x, ", ", out[i].y, ", ", out[i].z,
                                                     ", intensity ", out[i].intensity, ")"));
    }
  }
  return out;
}

}  // namespace roadcalib
