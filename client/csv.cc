#include "client/csv.h"

#include <algorithm>
#include <fstream>
#include <limits>
#include <sstream>

#include "absl/strings/ascii.h"
#include "absl/strings/match.h"
#include "absl/strings/numbers.h"
#include "absl/strings/str_cat.h"
#include "absl/strings/str_join.h"
#include "absl/strings/str_split.h"
#include "absl/strings/strip.h"
#include "core/calib_io.h"

namespace roadcalib::client {
namespace {

// Fields as RFC 4180 writes them on one line: a field in double quotes may hold commas, and ""
// for a quote. Null, or what is wrong: a quote left open (a quoted field may not span lines
// here), or text between a closing quote and the next comma.
const char* SplitLine(absl::string_view line, std::vector<std::string>* out) {
  out->clear();
  size_t i = 0;
  for (;;) {
    while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
    std::string field;
    if (i < line.size() && line[i] == '"') {
      bool closed = false;
      for (++i; i < line.size(); ++i) {
        if (line[i] != '"') {
          field.push_back(line[i]);
        } else if (i + 1 < line.size() && line[i + 1] == '"') {
          field.push_back('"');
          ++i;
        } else {
          closed = true;
          ++i;
          break;
        }
      }
      if (!closed) return "a quoted field is not closed on its line";
      while (i < line.size() && (line[i] == ' ' || line[i] == '\t')) ++i;
      if (i < line.size() && line[i] != ',') return "text after a quoted field's closing quote";
    } else {
      const size_t comma = std::min(line.find(',', i), line.size());
      field = std::string(absl::StripAsciiWhitespace(line.substr(i, comma - i)));
      i = comma;
    }
    out->push_back(std::move(field));
    if (i >= line.size()) return nullptr;
    ++i;  // the comma
  }
}

absl::Status RequireColumns(const CsvHeader& header, const std::string& name,
                            const std::vector<std::string>& columns) {
  std::vector<std::string> missing;
  for (const std::string& c : columns) {
    if (!header.Has(c)) {
      missing.push_back(c);
    } else if (absl::StatusOr<size_t> at = header.Find(c); !at.ok()) {
      return at.status();  // two columns answer to it
    }
  }
  if (missing.empty()) return absl::OkStatus();
  return absl::InvalidArgumentError(
      absl::StrCat(name, ": missing column(s) ", absl::StrJoin(missing, ", ")));
}

absl::StatusOr<std::string> Cell(const CsvHeader& header, const std::vector<std::string>& row,
                                 const std::string& column) {
  absl::StatusOr<size_t> at = header.Find(column);
  if (!at.ok()) return at.status();
  return row[*at];
}

absl::StatusOr<double> Number(const std::string& s, const std::string& name, int line,
                              const std::string& column) {
  double v = 0;
  if (absl::AsciiStrToLower(s) == "nan") return std::numeric_limits<double>::quiet_NaN();
  if (s.empty() || !absl::SimpleAtod(s, &v)) {
    return absl::InvalidArgumentError(
        absl::StrCat(name, ":", line, ": column '", column, "': '", s, "' is not a number"));
  }
  return v;
}

}  // namespace

void CsvHeader::Add(const std::string& name, size_t position) {
  if (names_.size() <= position) names_.resize(position + 1);
  names_[position] = name;
  exact_[name].push_back(position);
  folded_[absl::AsciiStrToLower(name)].push_back(position);
}

bool CsvHeader::Has(const std::string& column) const {
  return exact_.count(column) > 0 || folded_.count(absl::AsciiStrToLower(column)) > 0;
}

absl::StatusOr<size_t> CsvHeader::Find(const std::string& column) const {
  const std::vector<size_t>* at = nullptr;
  if (auto it = exact_.find(column); it != exact_.end()) {
    at = &it->second;
  } else if (auto f = folded_.find(absl::AsciiStrToLower(column)); f != folded_.end()) {
    at = &f->second;
  }
  if (at == nullptr) {
    return absl::InvalidArgumentError(absl::StrCat(file_, ": missing column '", column, "'"));
  }
  if (at->size() == 1) return at->front();
  std::vector<std::string> which;
  for (size_t p : *at)
    absl::StrAppend(&which.emplace_back(), "'", names_[p], "' (column ", p + 1, ")");
  return absl::InvalidArgumentError(absl::StrCat(
      file_, ":", line_, ": column '", column,
      "' is named more than once: ", absl::StrJoin(which, ", "), "; rename or remove all but one"));
}

std::string CsvField(absl::string_view field) {
  const bool quote =
      field.find_first_of(",\"\r\n") != absl::string_view::npos ||
      (!field.empty() && (field.front() == '#' || absl::ascii_isspace(field.front()) ||
                          absl::ascii_isspace(field.back())));
  if (!quote) return std::string(field);
  std::string out = "\"";
  for (char c : field) {
    if (c == '"') out += '"';
    out += c;
  }
  return out + "\"";
}

absl::StatusOr<CsvReader> CsvReader::Open(const std::string& path) {
  if (absl::Status s = CheckReadableFile(path); !s.ok()) return s;
  auto in = std::make_unique<std::ifstream>(path, std::ios::binary);
  if (!*in)
    return absl::PermissionDeniedError(absl::StrCat(path, ": cannot be opened for reading"));
  return FromStream(std::move(in), path);
}

absl::StatusOr<CsvReader> CsvReader::FromStream(std::unique_ptr<std::istream> in,
                                                const std::string& name) {
  CsvReader r;
  r.in_ = std::move(in);
  r.name_ = name;
  // The header is the first line that is neither blank nor a comment.
  for (absl::string_view line; r.NextContentLine(&line);) {
    if (absl::StartsWith(r.raw_, "\xFF\xFE") || absl::StartsWith(r.raw_, "\xFE\xFF")) {
      return absl::InvalidArgumentError(
          absl::StrCat(name, ": UTF-16 text; the format reads UTF-8 (save the file as UTF-8)"));
    }
    if (r.cr_only_) {
      return absl::InvalidArgumentError(absl::StrCat(
          name,
          ": lines end in a carriage return alone (an old Mac format); the format reads "
          "LF or CRLF line ends"));
    }
    std::vector<std::string> fields;
    if (const char* bad = SplitLine(line, &fields)) {
      return absl::InvalidArgumentError(absl::StrCat(name, ":", r.line_no_, ": ", bad));
    }
    auto header = std::make_shared<CsvHeader>(name, r.line_no_);
    for (size_t i = 0; i < fields.size(); ++i) {
      // An unnamed column (a spreadsheet's trailing comma on every row) is an extra column, which
      // the format ignores: it is never looked up, so it is not indexed.
      if (!fields[i].empty()) header->Add(fields[i], i);
    }
    r.header_ = std::move(header);
    r.columns_ = fields.size();
    return r;
  }
  if (r.in_->bad()) return absl::InvalidArgumentError(absl::StrCat(name, ": cannot be read"));
  return absl::InvalidArgumentError(absl::StrCat(name, ": no header row"));
}

bool CsvReader::NextContentLine(absl::string_view* line) {
  while (std::getline(*in_, raw_)) {
    ++line_no_;
    *line = raw_;
    if (line_no_ == 1) absl::ConsumePrefix(line, "\xEF\xBB\xBF");  // else glued to column 1
    *line = absl::StripTrailingAsciiWhitespace(*line);
    // Lines that end in CR alone read as one: said before a leading comment could hide the rest.
    if (line_no_ == 1 && absl::StrContains(*line, '\r')) {
      cr_only_ = true;
      return true;
    }
    const absl::string_view stripped = absl::StripLeadingAsciiWhitespace(*line);
    if (!stripped.empty() && stripped[0] != '#') return true;
  }
  return false;
}

absl::StatusOr<bool> CsvReader::Next() {
  for (absl::string_view line; NextContentLine(&line);) {
    if (const char* bad = SplitLine(line, &fields_)) {
      return absl::InvalidArgumentError(absl::StrCat(name_, ":", line_no_, ": ", bad));
    }
    if (fields_.size() != columns_) {
      return absl::InvalidArgumentError(absl::StrCat(name_, ":", line_no_, ": ", fields_.size(),
                                                     " fields, the header has ", columns_));
    }
    return true;
  }
  if (in_->bad()) {
    return absl::InvalidArgumentError(
        absl::StrCat(name_, ": cannot be read after line ", line_no_));
  }
  fields_.clear();
  return false;
}

absl::Status CsvReader::Require(const std::vector<std::string>& columns) const {
  return RequireColumns(*header_, name_, columns);
}

absl::StatusOr<std::string> CsvReader::Str(const std::string& column) const {
  return Cell(*header_, fields_, column);
}

absl::StatusOr<double> CsvReader::Num(const std::string& column) const {
  absl::StatusOr<std::string> s = Str(column);
  if (!s.ok()) return s.status();
  return Number(*s, name_, line_no_, column);
}

absl::StatusOr<CsvTable> CsvTable::ReadAll(absl::StatusOr<CsvReader> reader) {
  if (!reader.ok()) return reader.status();
  CsvTable t;
  t.name_ = reader->name();
  t.header_ = reader->header_;
  for (;;) {
    absl::StatusOr<bool> more = reader->Next();
    if (!more.ok()) return more.status();
    if (!*more) break;
    t.rows_.push_back(std::move(reader->fields_));
    t.line_numbers_.push_back(reader->line());
  }
  return t;
}

absl::StatusOr<CsvTable> CsvTable::Read(const std::string& path) {
  return ReadAll(CsvReader::Open(path));
}

absl::StatusOr<CsvTable> CsvTable::Parse(const std::string& text, const std::string& name) {
  return ReadAll(CsvReader::FromStream(std::make_unique<std::istringstream>(text), name));
}

absl::Status CsvTable::Require(const std::vector<std::string>& columns) const {
  return RequireColumns(*header_, name_, columns);
}

absl::StatusOr<std::string> CsvTable::Str(size_t row, const std::string& column) const {
  return Cell(*header_, rows_[row], column);
}

absl::StatusOr<double> CsvTable::Num(size_t row, const std::string& column) const {
  absl::StatusOr<std::string> s = Str(row, column);
  if (!s.ok()) return s.status();
  return Number(*s, name_, line_numbers_[row], column);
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
