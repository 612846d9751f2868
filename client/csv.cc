#include "client/csv.h"

#include <fstream>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"

namespace roadcalib::client {
namespace {

std::vector<std::string> SplitLine(const std::string& line) {
  std::vector<std::string> out;
  for (absl::string_view f : absl::StrSplit(line, ',')) {
    std::string s(absl::StripAsciiWhitespace(f));
    if (s.size() >= 2 && s.front() == '"' && s.back() == '"') s = s.substr(1, s.size() - 2);
    out.push_back(std::move(s));
  }
  return out;
}

}  // namespace

absl::StatusOr<CsvTable> CsvTable::Read(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return absl::NotFoundError(absl::StrCat(path, ": no such file"));
  std::stringstream ss;
  ss << in.rdbuf();
  return Parse(ss.str(), path);
}

absl::StatusOr<CsvTable> CsvTable::Parse(const std::string& text, const std::string& name) {
  CsvTable t;
  t.name_ = name;
  bool have_header = false;
  int line_no = 0;
  size_t columns = 0;
  absl::string_view body = text;
  absl::ConsumePrefix(&body, "\xEF\xBB\xBF");  // a BOM would glue itself to the first column
  for (absl::string_view raw : absl::StrSplit(body, '\n')) {
    ++line_no;
    std::string line(absl::StripTrailingAsciiWhitespace(raw));
    const std::string stripped(absl::StripLeadingAsciiWhitespace(line));
    if (stripped.empty() || stripped[0] == '#') continue;
    std::vector<std::string> fields = SplitLine(line);
    if (!have_header) {
      for (size_t i = 0; i < fields.size(); ++i) {
        const std::string col = absl::AsciiStrToLower(fields[i]);
        if (col.empty()) {
          return absl::InvalidArgumentError(
              absl::StrCat(name, ":", line_no, ": empty column name in the header"));
        }
        if (!t.index_.emplace(col, i).second) {
          return absl::InvalidArgumentError(
              absl::StrCat(name, ":", line_no, ": duplicate column '", col, "'"));
        }
      }
      columns = fields.size();
      have_header = true;
      continue;
    }
    if (fields.size() != columns) {
      return absl::InvalidArgumentError(absl::StrCat(name, ":", line_no, ": ", fields.size(),
                                                     " fields, the header has ", columns));
    }
    t.rows_.push_back(std::move(fields));
    t.line_numbers_.push_back(line_no);
  }
  if (!have_header) return absl::InvalidArgumentError(absl::StrCat(name, ": no header row"));
  return t;
}

absl::Status CsvTable::Require(const std::vector<std::string>& columns) const {
  std::vector<std::string> missing;
  for (const std::string& c : columns) {
    if (!Has(c)) missing.push_back(c);
  }
  if (missing.empty()) return absl::OkStatus();
  return absl::InvalidArgumentError(
      absl::StrCat(name_, ": missing column(s) ", absl::StrJoin(missing, ", ")));
}

absl::StatusOr<std::string> CsvTable::Str(size_t row, const std::string& column) const {
  auto it = index_.find(column);
  if (it == index_.end()) {
    return absl::InvalidArgumentError(absl::StrCat(name_, ": missing column '", column, "'"));
  }
  return rows_[row][it->second];
}

absl::StatusOr<double> CsvTable::Num(size_t row, const std::string& column) const {
  absl::StatusOr<std::string> s = Str(row, column);
  if (!s.ok()) return s.status();
  double v = 0;
  const std::string lower = absl::AsciiStrToLower(*s);
  if (lower == "nan") return std::numeric_limits<double>::quiet_NaN();
  if (s->empty() || !absl::SimpleAtod(*s, &v)) {
    return absl::InvalidArgumentError(absl::StrCat(name_, ":", line_numbers_[row], ": column '",
                                                   column, "': '", *s, "' is not a number"));
  }
  return v;
}

absl::StatusOr<std::vector<double>> CsvTable::Nums(size_t row,
                                                   const std::vector<std::string>& columns) const {
  std::vector<double> out;
  out.reserve(columns.size());
  for (const std::string& c : columns) {
    absl::StatusOr<double> v = Num(row, c);
    if (!v.ok()) return v.status();
    out.push_back(*v);
  }
  return out;
}

}  // namespace roadcalib::client
