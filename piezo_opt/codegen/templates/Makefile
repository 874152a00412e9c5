# Makefile for the generated RBF feedforward code (piezo_opt.codegen)
CC ?= cc
CFLAGS ?= {cflags}
LDLIBS = -lm
SRC = rbf_update.c rbf_feedforward.c{memory_src}
HDR = rbf_update.h rbf_feedforward.h rbf_config.h rbf_params.h{memory_hdr}{float_hdr}

all: main_example {library}{memory_exe}

main_example: main_example.c $(SRC) $(HDR)
	$(CC) $(CFLAGS) -o $@ main_example.c $(SRC) $(LDLIBS)

{memory_rule}{library}: $(SRC) $(HDR)
	$(CC) $(CFLAGS) -fPIC -shared -o $@ $(SRC) $(LDLIBS)

%.o: %.c $(HDR)
	$(CC) $(CFLAGS) -c -o $@ $<

clean:
	rm -f main_example {library}{memory_exe} *.o

.PHONY: all clean
