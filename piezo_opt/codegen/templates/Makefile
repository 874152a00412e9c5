# Makefile for the generated RBF feedforward code (piezo_opt.codegen)
CC ?= cc
CFLAGS ?= {cflags}
LDLIBS = -lm
SRC = rbf_update.c rbf_feedforward.c
HDR = rbf_update.h rbf_feedforward.h rbf_config.h rbf_params.h{float_hdr}

all: main_example {library}

main_example: main_example.c $(SRC) $(HDR)
	$(CC) $(CFLAGS) -o $@ main_example.c $(SRC) $(LDLIBS)

{library}: $(SRC) $(HDR)
	$(CC) $(CFLAGS) -fPIC -shared -o $@ $(SRC) $(LDLIBS)

%.o: %.c $(HDR)
	$(CC) $(CFLAGS) -c -o $@ $<

clean:
	rm -f main_example {library} *.o

.PHONY: all clean
