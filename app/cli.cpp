#include "app/cli.h"

#include <cstdio>
#include <stdexcept>

#include "runtime/cl_error.h"

namespace clg::cli {

Args::Args(std::string command, std::string summary, std::vector<Option> options)
    : command_(std::move(command)), summary_(std::move(summary)), options_(std::move(options)) {
  options_.push_back({"help", "", "show this help", ""});
}

const Option& Args::find(const std::string& name) const {
  for (const auto& o : options_)
    if (o.name == name) return o;
  throw Error(command_ + ": unknown option --" + name + " (see " + command_ + " --help)");
}

bool Args::parse(int argc, char** argv) {
  for (int i = 0; i < argc; ++i) {
    std::string a = argv[i];
    if (a.rfind("--", 0) != 0) {
      positional_.push_back(a);
      continue;
    }
    std::string name = a.substr(2), value;
    auto eq = name.find('=');
    bool inline_value = eq != std::string::npos;
    if (inline_value) {
      value = name.substr(eq + 1);
      name = name.substr(0, eq);
    }
    const Option& o = find(name);
    if (o.value.empty()) {
      if (inline_value) throw Error(command_ + ": --" + name + " takes no value");
      value = "1";
    } else if (!inline_value) {
      if (i + 1 >= argc) throw Error(command_ + ": --" + name + " needs a value (" + o.value + ")");
      value = argv[++i];
    }
    values_[name] = value;
  }
  if (given("help")) {
    std::fputs(help().c_str(), stdout);
    return false;
  }
  return true;
}

bool Args::flag(const std::string& name) const {
  find(name);
  return given(name);
}

std::string Args::str(const std::string& name) const {
  const Option& o = find(name);
  auto it = values_.find(name);
  return it == values_.end() ? o.default_value : it->second;
}

long Args::integer(const std::string& name) const {
  std::string v = str(name);
  try {
    size_t pos = 0;
    long r = std::stol(v, &pos);
    if (pos == v.size()) return r;
  } catch (const std::exception&) {
  }
  throw Error(command_ + ": --" + name + " expects an integer, got '" + v + "'");
}

double Args::number(const std::string& name) const {
  std::string v = str(name);
  try {
    size_t pos = 0;
    double r = std::stod(v, &pos);
    if (pos == v.size()) return r;
  } catch (const std::exception&) {
  }
  throw Error(command_ + ": --" + name + " expects a number, got '" + v + "'");
}

std::string Args::help() const {
  std::string out = "usage: clgraph " + command_ + " [options]\n\n" + summary_ + "\n\noptions:\n";
  for (const auto& o : options_) {
    std::string left = "  --" + o.name + (o.value.empty() ? "" : " " + o.value);
    char line[512];
    std::snprintf(line, sizeof line, "%-28s %s%s\n", left.c_str(), o.help.c_str(),
                  o.default_value.empty() ? "" : (" (default: " + o.default_value + ")").c_str());
    out += line;
  }
  return out;
}

}  // namespace clg::cli
