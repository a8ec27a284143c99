// OwlCheck: load OWL (RDF/XML) files with the OWL API -- the parser Protege
// uses -- and report, for each file, what Protege would silently drop or
// complain about:
//
//   * unparsed triples: RDF triples the OWL API's RDF/XML parser could not
//     turn into any axiom or annotation;
//   * OWL 2 DL profile violations (new OWL2DLProfile().checkOntology(ont));
//   * owl:imports that could not be resolved from the local directories;
//   * the parse error, if the file does not load at all.
//
// Written against OWL API 5.1 (Debian package libowlapi-java, 5.1.20 in
// bookworm). Used by kbs/owlapi_check.py, which compiles and runs it.
//
// Usage: java -cp <owlapi classpath>:<dir> OwlCheck [--import-dir DIR]... [--save-dir DIR] FILE...
//
// --save-dir DIR: each file that loads is also saved into DIR, under its own
// file name, as RDF/XML with the prefixes it was read with -- what Protege's
// File > Save writes for an ontology opened from RDF/XML (the round-trip test).
//
// owl:imports are resolved ONLY locally: every *.owl file in the directory of
// each given file (and in each --import-dir) is mapped from its ontology IRI to
// its path with an AutoIRIMapper; an import not found there is reported as a
// missing import -- the network is never contacted.
//
// Unparsed triples: OWL API 5.1's RDFParserMetaData.getUnparsedTriples() omits
// leftover triples whose predicate is "single valued" (owl:onProperty,
// owl:someValuesFrom, rdf:first, ...), although the parser does log them
// ("Unparsed triple: s -> p -> o", at INFO, from OWLRDFConsumer). So the
// parser's log is captured (slf4j -> java.util.logging, needs slf4j-jdk14 on
// the classpath) and both sources are merged. WARN/ERROR log lines of the
// parser are reported as "warnings" (informational; they do not fail a file).
//
// Output: one JSON object per line per file, in argument order:
//   {"file": ..., "ok": bool, "loaded": bool, "format": ..., "ontology_iri": ...,
//    "triple_count": n, "unparsed_triples": [...], "dl_violations": [...],
//    "missing_imports": [...], "guessed_declarations": [...],
//    "warnings": [...], "error": ...}
// Exit code: 0 if every file loaded with no unparsed triples, no DL
// violations and no missing imports; 1 otherwise; 2 on bad usage.

import java.io.File;
import java.util.ArrayList;
import java.util.Collection;
import java.util.LinkedHashSet;
import java.util.List;
import java.util.Map;
import java.util.Optional;
import java.util.Set;
import java.util.logging.Handler;
import java.util.logging.Level;
import java.util.logging.LogManager;
import java.util.logging.LogRecord;
import java.util.logging.Logger;
import java.util.stream.Collectors;

import org.semanticweb.owlapi.apibinding.OWLManager;
import org.semanticweb.owlapi.formats.RDFXMLDocumentFormat;
import org.semanticweb.owlapi.io.FileDocumentSource;
import org.semanticweb.owlapi.io.OWLOntologyLoaderMetaData;
import org.semanticweb.owlapi.io.OWLParser;
import org.semanticweb.owlapi.io.OWLParserException;
import org.semanticweb.owlapi.io.RDFNode;
import org.semanticweb.owlapi.io.RDFTriple;
import org.semanticweb.owlapi.io.UnparsableOntologyException;
import org.semanticweb.owlapi.model.IRI;
import org.semanticweb.owlapi.model.MissingImportHandlingStrategy;
import org.semanticweb.owlapi.model.OWLDocumentFormat;
import org.semanticweb.owlapi.model.OWLOntology;
import org.semanticweb.owlapi.model.OWLOntologyIRIMapper;
import org.semanticweb.owlapi.model.OWLOntologyLoaderConfiguration;
import org.semanticweb.owlapi.model.OWLOntologyManager;
import org.semanticweb.owlapi.model.OWLOntologyStorageException;
import org.semanticweb.owlapi.profiles.OWL2DLProfile;
import org.semanticweb.owlapi.profiles.OWLProfileReport;
import org.semanticweb.owlapi.profiles.OWLProfileViolation;
import org.semanticweb.owlapi.util.AutoIRIMapper;

public final class OwlCheck {

    private static final String UNPARSED_PREFIX = "Unparsed triple: ";

    /** Maps ontology IRIs to local files; anything else to a file that does
     *  not exist, so that an unknown import fails fast instead of going to
     *  the network. */
    static final class LocalOnlyIRIMapper implements OWLOntologyIRIMapper {
        private final List<AutoIRIMapper> mappers = new ArrayList<>();
        private final List<String> dirs = new ArrayList<>();

        LocalOnlyIRIMapper(Collection<File> directories) {
            for (File d : directories) {
                mappers.add(new AutoIRIMapper(d, false));
                dirs.add(d.getPath());
            }
        }

        @Override
        public IRI getDocumentIRI(IRI ontologyIRI) {
            for (AutoIRIMapper m : mappers) {
                IRI doc = m.getDocumentIRI(ontologyIRI);
                if (doc != null) {
                    return doc;
                }
            }
            String safe = ontologyIRI.toString().replaceAll("[^A-Za-z0-9._-]", "_");
            return IRI.create(new File("/nonexistent/owlcheck-import-not-found-locally/" + safe).toURI());
        }

        String describeDirs() {
            return String.join(", ", dirs);
        }
    }

    /** Collects the OWL API's log records (via slf4j-jdk14) for the file
     *  being checked. */
    static final class Capture extends Handler {
        final List<String> unparsed = new ArrayList<>();
        final List<String> warnings = new ArrayList<>();

        void reset() {
            unparsed.clear();
            warnings.clear();
        }

        @Override
        public void publish(LogRecord r) {
            String msg = r.getMessage();
            if (msg == null) {
                return;
            }
            if (msg.startsWith(UNPARSED_PREFIX)) {
                unparsed.add(msg.substring(UNPARSED_PREFIX.length()).trim());
            } else if (r.getLevel().intValue() >= Level.WARNING.intValue()) {
                String name = r.getLoggerName() == null ? "" : r.getLoggerName();
                warnings.add(name.substring(name.lastIndexOf('.') + 1) + ": " + msg.trim());
            }
        }

        @Override
        public void flush() {
        }

        @Override
        public void close() {
        }
    }

    static final class Result {
        String file;
        boolean loaded;
        String format;
        String ontologyIri;
        int tripleCount = -1;
        final Set<String> unparsed = new LinkedHashSet<>();
        final List<String> violations = new ArrayList<>();
        final List<String> missingImports = new ArrayList<>();
        final List<String> guessed = new ArrayList<>();
        final List<String> warnings = new ArrayList<>();
        String error;
        String savedTo;

        boolean ok() {
            return loaded && error == null && unparsed.isEmpty() && violations.isEmpty()
                    && missingImports.isEmpty();
        }

        String toJson() {
            StringBuilder out = new StringBuilder("{");
            out.append("\"file\": ").append(json(file));
            out.append(", \"ok\": ").append(ok());
            out.append(", \"loaded\": ").append(loaded);
            out.append(", \"format\": ").append(json(format));
            out.append(", \"ontology_iri\": ").append(json(ontologyIri));
            out.append(", \"triple_count\": ").append(tripleCount);
            out.append(", \"unparsed_triples\": ").append(json(new ArrayList<>(unparsed)));
            out.append(", \"dl_violations\": ").append(json(violations));
            out.append(", \"missing_imports\": ").append(json(missingImports));
            out.append(", \"guessed_declarations\": ").append(json(guessed));
            out.append(", \"warnings\": ").append(json(warnings));
            out.append(", \"error\": ").append(json(error));
            out.append(", \"saved_to\": ").append(json(savedTo));
            return out.append("}").toString();
        }
    }

    public static void main(String[] args) {
        List<File> files = new ArrayList<>();
        Set<File> importDirs = new LinkedHashSet<>();
        File saveDir = null;
        for (int i = 0; i < args.length; i++) {
            if (args[i].equals("--save-dir")) {
                if (i + 1 >= args.length) {
                    System.err.println("OwlCheck: --save-dir needs a directory");
                    System.exit(2);
                }
                saveDir = new File(args[++i]).getAbsoluteFile();
            } else if (args[i].equals("--import-dir")) {
                if (i + 1 >= args.length) {
                    System.err.println("OwlCheck: --import-dir needs a directory");
                    System.exit(2);
                }
                importDirs.add(new File(args[++i]).getAbsoluteFile());
            } else if (args[i].equals("-h") || args[i].equals("--help")) {
                System.err.println("usage: OwlCheck [--import-dir DIR]... [--save-dir DIR] FILE.owl...");
                System.exit(2);
            } else {
                files.add(new File(args[i]));
            }
        }
        if (files.isEmpty()) {
            System.err.println("usage: OwlCheck [--import-dir DIR]... [--save-dir DIR] FILE.owl...");
            System.exit(2);
        }
        for (File f : files) {
            File parent = f.getAbsoluteFile().getParentFile();
            if (parent != null && parent.isDirectory()) {
                importDirs.add(parent);
            }
        }

        // Route the OWL API's slf4j logging (slf4j-jdk14) into our handler only.
        LogManager.getLogManager().reset();
        Logger root = Logger.getLogger("");
        root.setLevel(Level.INFO);
        Capture capture = new Capture();
        capture.setLevel(Level.ALL);
        root.addHandler(capture);

        boolean allOk = true;
        for (File f : files) {
            Result r = checkOne(f, importDirs, capture, saveDir);
            System.out.println(r.toJson());
            System.out.flush();
            allOk &= r.ok();
        }
        System.exit(allOk ? 0 : 1);
    }

    static String tripleString(RDFTriple t) {
        RDFNode o = t.getObject();
        String obj = o.isLiteral() ? o.toString() : String.valueOf(o.getIRI());
        return t.getSubject().getIRI() + " -> " + t.getPredicate().getIRI() + " -> " + obj;
    }

    static Result checkOne(File file, Collection<File> importDirs, Capture capture, File saveDir) {
        Result r = new Result();
        r.file = file.getPath();
        if (!file.isFile()) {
            r.error = "file not found: " + file.getPath();
            return r;
        }
        capture.reset();
        // A fresh manager per file: each file's own loader metadata, and no
        // "ontology already exists" clash when one file imports another.
        OWLOntologyManager manager = OWLManager.createOWLOntologyManager();
        LocalOnlyIRIMapper mapper = new LocalOnlyIRIMapper(importDirs);
        manager.getIRIMappers().clear();
        manager.getIRIMappers().add(mapper);
        manager.addMissingImportListener(event -> {
            Throwable cause = event.getCreationException();
            r.missingImports.add(event.getImportedOntologyURI()
                    + " (no local file in " + mapper.describeDirs() + " has this ontology IRI: "
                    + firstLine(cause == null ? "" : String.valueOf(cause.getMessage())) + ")");
        });
        OWLOntologyLoaderConfiguration config = new OWLOntologyLoaderConfiguration()
                .setMissingImportHandlingStrategy(MissingImportHandlingStrategy.SILENT)
                .setConnectionTimeout(1000);
        try {
            OWLOntology ont = manager.loadOntologyFromOntologyDocument(
                    new FileDocumentSource(file, new RDFXMLDocumentFormat()), config);
            r.loaded = true;
            r.ontologyIri = ont.getOntologyID().getOntologyIRI().map(IRI::toString).orElse(null);
            List<String> metaUnparsed = new ArrayList<>();
            OWLDocumentFormat format = manager.getOntologyFormat(ont);
            if (format != null) {
                r.format = format.getKey();
                Optional<OWLOntologyLoaderMetaData> meta = format.getOntologyLoaderMetaData();
                if (meta.isPresent()) {
                    r.tripleCount = meta.get().getTripleCount();
                    meta.get().getUnparsedTriples().map(OwlCheck::tripleString).sorted()
                            .forEach(metaUnparsed::add);
                    meta.get().getGuessedDeclarations().entries().stream()
                            .map(e -> e.getKey() + " guessed as " + e.getValue().getSimpleName())
                            .sorted().forEach(r.guessed::add);
                }
            }
            capture.unparsed.stream().sorted().forEach(r.unparsed::add);
            r.unparsed.addAll(metaUnparsed);
            OWLProfileReport report = new OWL2DLProfile().checkOntology(ont);
            for (OWLProfileViolation v : report.getViolations()) {
                r.violations.add(v.toString().trim());
            }
            if (saveDir != null) {
                RDFXMLDocumentFormat out = new RDFXMLDocumentFormat();
                if (format != null && format.isPrefixOWLDocumentFormat()) {
                    out.copyPrefixesFrom(format.asPrefixOWLDocumentFormat());
                }
                File target = new File(saveDir, file.getName());
                try {
                    manager.saveOntology(ont, out, IRI.create(target.toURI()));
                    r.savedTo = target.getPath();
                } catch (OWLOntologyStorageException e) {
                    r.error = "the OWL API could not save " + file.getPath() + " to " + target.getPath()
                            + ": " + e.getMessage();
                }
            }
        } catch (UnparsableOntologyException e) {
            StringBuilder sb = new StringBuilder("could not parse " + file.getPath() + " as RDF/XML");
            for (Map.Entry<OWLParser, OWLParserException> en : e.getExceptions().entrySet()) {
                sb.append("\n[").append(en.getKey().getClass().getSimpleName()).append("] ")
                        .append(String.valueOf(en.getValue().getMessage()).trim());
            }
            r.error = sb.toString();
        } catch (Exception | LinkageError e) {
            r.error = "the OWL API failed while loading " + file.getPath() + ": "
                    + e.getClass().getName() + ": " + e.getMessage();
        }
        r.warnings.addAll(capture.warnings);
        return r;
    }

    static String firstLine(String s) {
        int nl = s.indexOf('\n');
        return (nl < 0 ? s : s.substring(0, nl)).trim();
    }

    static String json(List<String> items) {
        return items.stream().map(OwlCheck::json).collect(Collectors.joining(", ", "[", "]"));
    }

    static String json(String s) {
        if (s == null) {
            return "null";
        }
        StringBuilder sb = new StringBuilder("\"");
        for (int i = 0; i < s.length(); i++) {
            char c = s.charAt(i);
            switch (c) {
                case '"': sb.append("\\\""); break;
                case '\\': sb.append("\\\\"); break;
                case '\n': sb.append("\\n"); break;
                case '\r': sb.append("\\r"); break;
                case '\t': sb.append("\\t"); break;
                default:
                    if (c < 0x20) {
                        sb.append(String.format("\\u%04x", (int) c));
                    } else {
                        sb.append(c);
                    }
            }
        }
        return sb.append('"').toString();
    }
}
